"""Benchmark: arj.sim.camera.render_depth against MuJoCo C's mj_multiRay, same scenes, same rays, same run.

Scenes: the mug of ``arj.sim.objects`` on the table (22 geoms), a cluttered scene (mug + 14 distractors +
table, 37 geoms), 320 x 180 D435 views from 0.3-0.55 m above the table, tilted up to ~20 deg; and a mesh
scene (``build_scene("mesh")``: the table and six triangle meshes at tilted poses, 22,032 triangles, every
one in view of every camera, cameras 0.3-0.55 m above the table looking at the meshes).

CPU (default): batch 16 (top level: cluttered), the mug and the mesh scene at batch 16 in ``cases``; C is a
loop of ``mj_multiRay`` over the same images (for meshes it walks each mesh's BVH). ``bytes_per_ray`` = XLA
temporaries of the compiled render (``memory_analysis().temp_size_in_bytes``) / rays. Each case has
``name`` (= ``case``) and ``triangles`` (mesh triangles in the scene; ``triangles_in_view_min``: the fewest
wholly inside one image's view).

``--gpu``: images/s at batch 1024 for 320 x 180 and at batch 4096 for 64 x 64 on ``jax.devices()[0]``;
agreement with C is checked on the first ``--check`` images of each batch (C runs on the host CPU), and C's
per-image time is measured on those. ``cluttered_cull_cond`` is the cluttered case with the other
``cull_cond`` (slot groups in conditionals instead of loops, or back).

Culling (``arj.sim.camera.render_geoms(cull=...)``): every case culls unless ``--no-cull``; ``cluttered_nocull``
is the cluttered case with ``cull=False`` in the same run. ``--sweep`` times only arj (no C) on the cluttered
and mug scenes over ``--sweep-chunks`` x ``--sweep-band-rows`` x ``--sweep-groups`` x ``--sweep-conds`` and
``cull=False`` per chunk, and prints them fastest first.

Agreement keys (``depth_agree_fraction``, ``hit_mismatch_fraction``, ``max_abs_diff_m``) compare with stock
``mj_multiRay``; the ``exact_c_*`` keys compare with ``mj_multiRay`` on a model copy with ``body_bvhadr = -1``,
which tests every geom and equals ``mj_ray``. They differ because stock mj_multiRay (MuJoCo 4.0.1) culls a
body by a bounding sphere centred at ``bvh_aabb[:3] + xipos`` without rotating that inertial-frame offset:
for a body with turned principal axes (arj's mug) it misses real hits (up to ~9 cm of depth on a few pixels).

Prints one JSON object last.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from arj.sim.meshes import icosphere, twisted_prism


def torus(n_major: int, n_minor: int, R: float, r: float):
    """Closed, outward-wound torus: float64[V, 3] vertices (m), int[F, 3] faces (2 n_major n_minor triangles)."""
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    u, w = 2 * np.pi * i / n_major, 2 * np.pi * j / n_minor
    v = np.stack([(R + r * np.cos(w)) * np.cos(u), (R + r * np.cos(w)) * np.sin(u), r * np.sin(w)], -1).reshape(-1, 3)
    a = (i * n_minor + j).reshape(-1)
    b = (((i + 1) % n_major) * n_minor + j).reshape(-1)
    c = (((i + 1) % n_major) * n_minor + (j + 1) % n_minor).reshape(-1)
    d = (i * n_minor + (j + 1) % n_minor).reshape(-1)
    return v, np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])


# the mesh scene: (mesh, position on the table (m), roll / pitch / yaw (deg)); 22,032 triangles
MESH_OBJECTS = (
    ("ico_big", (0.03, 0.02, 0.045), (10, 20, 30)),
    ("ico_small", (-0.05, 0.05, 0.03), (40, 10, 0)),
    ("prism", (-0.055, -0.03, 0.045), (70, 15, 20)),
    ("star", (0.06, -0.045, 0.04), (20, 60, 10)),
    ("torus", (0.0, -0.01, 0.015), (15, 10, 40)),
    ("ico_lo", (0.06, 0.06, 0.025), (0, 0, 0)),
)


def _mesh_assets():
    return {"ico_big": (icosphere(4), 0.04), "ico_small": (icosphere(4), 0.025), "ico_lo": (icosphere(3), 0.02),
            "prism": (twisted_prism(48, 40, 0.03, 0.09, 1.5), 1.0),
            "star": (twisted_prism(40, 30, 0.035, 0.07, 0.8, star=0.4), 1.0),
            "torus": (torus(64, 32, 0.045, 0.012), 1.0)}


def build_scene(kind: str, seed: int = 0):
    import mujoco

    spec = mujoco.MjSpec()
    if kind == "mesh":
        spec.add_material(name="m", rgba=[0.6, 0.55, 0.5, 1.0])
        spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.5, 0.5, 0.01], material="m")
        for name, ((v, f), scale) in _mesh_assets().items():
            spec.add_mesh(name=name, uservert=(v * scale).reshape(-1).tolist(), userface=f.reshape(-1).tolist())
        rng = np.random.default_rng(seed)
        for name, pos, rpy in MESH_OBJECTS:
            body = spec.worldbody.add_body(name=name, pos=list(pos), euler=list(rpy))
            body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, contype=0, conaffinity=0,
                          rgba=[*rng.uniform(0.2, 1.0, 3), 1.0])
        m = spec.compile()
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        return m, d
    try:
        from arj.sim import catalog, objects
        mat = objects.add_material(spec, (0.6, 0.55, 0.5, 1.0))
        spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.5, 0.5, 0.01], material=mat)
        catalog.add_object(spec, "mug", prefix="mug")
        dist = objects.add_distractors(spec, 14, seed=seed) if kind == "cluttered" else ()
    except ImportError:  # stand-alone fallback: a mug of 16 box staves, a bottom and a capsule handle
        spec.add_material(name="m", rgba=[0.6, 0.55, 0.5, 1.0])
        spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.5, 0.5, 0.01], material="m")
        body = spec.worldbody.add_body(name="mug")
        for k in range(16):
            a = 2 * math.pi * k / 16
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.003, 0.0085, 0.045],
                          pos=[0.037 * math.cos(a), 0.037 * math.sin(a), 0.045],
                          quat=[math.cos(a / 2), 0, 0, math.sin(a / 2)], material="m")
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.004], pos=[0, 0, 0.004], material="m")
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.006, 0, 0], fromto=[0.066, 0, 0.022, 0.066, 0, 0.072],
                      material="m")
        dist = ()
        if kind == "cluttered":
            rng = np.random.default_rng(seed)
            for k in range(14):
                t = [mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE][k % 3]
                spec.worldbody.add_geom(type=t, size=list(rng.uniform(0.01, 0.03, 3)), material="m",
                                        pos=[*rng.uniform(-0.2, 0.2, 2), 0.02], rgba=[*rng.uniform(0.1, 1, 3), 1])
    m = spec.compile()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed + 1)
    if dist:  # place the distractors on the table around the mug
        for k, info in enumerate(dist):
            bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, info.body)
            mid = m.body_mocapid[bid]
            while True:
                xy = rng.uniform(-0.2, 0.2, 2)
                if np.hypot(*xy) > 0.1:
                    break
            d.mocap_pos[mid] = [xy[0], xy[1], info.z]
            yaw = rng.uniform(-np.pi, np.pi)
            d.mocap_quat[mid] = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
    mujoco.mj_forward(m, d)
    return m, d


def camera_poses(B: int, seed: int = 0):
    from arj.geometry import pose_from_xyzrpy

    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-0.08, 0.08, (2, B))
    z = rng.uniform(0.3, 0.55, B)
    roll = np.pi + rng.uniform(-0.35, 0.35, B)
    pitch = rng.uniform(-0.35, 0.35, B)
    yaw = rng.uniform(-np.pi, np.pi, B)
    return np.asarray(pose_from_xyzrpy(x, y, z, roll, pitch, yaw), np.float64)


def look_at_poses(B: int, seed: int = 0, target=(0.0, 0.0, 0.04)):
    """float64[B, 4, 4] OpenCV cameras 0.3-0.55 m above the table (x, y within 8 cm of the centre) looking at
    ``target`` (m) within 1 cm, turned about the optical axis at random."""
    rng = np.random.default_rng(seed)
    eye = np.c_[rng.uniform(-0.08, 0.08, (B, 2)), rng.uniform(0.3, 0.55, B)]
    T = np.tile(np.eye(4), (B, 1, 1))
    for b in range(B):
        z = np.asarray(target) + rng.uniform(-0.01, 0.01, 3) - eye[b]
        z /= np.linalg.norm(z)
        yaw = rng.uniform(-np.pi, np.pi)
        x = np.cross(z, [math.cos(yaw), math.sin(yaw), 0.0])
        x /= np.linalg.norm(x)
        T[b, :3, :3] = np.stack([x, np.cross(z, x), z], -1)
        T[b, :3, 3] = eye[b]
    return T


def triangles_in_view(m, d, T, intr):
    """int[B]: mesh triangles of the model whose three vertices all lie in front of camera b and project inside
    its image."""
    counts = np.zeros(T.shape[0], int)
    for g in np.nonzero(m.geom_type == 7)[0]:  # mjGEOM_MESH
        mid = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]].astype(np.float64)
        f = m.mesh_face[m.mesh_faceadr[mid]:m.mesh_faceadr[mid] + m.mesh_facenum[mid]]
        world = v @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        for b in range(T.shape[0]):
            c = (world - T[b, :3, 3]) @ T[b, :3, :3]
            z = c[:, 2]
            u = intr.fx * c[:, 0] / np.where(z > 0, z, 1) + intr.cx
            w = intr.fy * c[:, 1] / np.where(z > 0, z, 1) + intr.cy
            ok = (z > 0) & (u >= -0.5) & (u <= intr.width - 0.5) & (w >= -0.5) & (w <= intr.height - 0.5)
            counts[b] += int(np.sum(np.all(ok[f], -1)))
    return counts


def c_render(m, d, T, intr, max_depth):
    """mj_multiRay per image: (z-depth float64[B, H, W] with 0 = no hit, geom id int32, seconds per image)."""
    import mujoco

    H, W = intr.height, intr.width
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    r = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones((H, W))], -1).reshape(-1, 3)
    vecs = [np.ascontiguousarray((r @ np.asarray(T[b, :3, :3]).T).reshape(-1)) for b in range(T.shape[0])]
    dist = np.zeros((T.shape[0], H * W))
    ids = np.zeros((T.shape[0], H * W), np.int32)
    t0 = time.perf_counter()
    for b in range(T.shape[0]):
        mujoco.mj_multiRay(m, d, np.asarray(T[b, :3, 3], np.float64), vecs[b], None, 1, -1, ids[b], dist[b], None,
                           H * W, 1e10)
    sec = (time.perf_counter() - t0) / T.shape[0]
    hit = (dist >= 0) & (dist <= max_depth)
    return np.where(hit, dist, 0.0).reshape(-1, H, W), np.where(hit, ids, -1).reshape(-1, H, W), sec


def agreement(depth, cd):
    depth = np.asarray(depth, np.float64)
    hit_j, hit_c = depth > 0, cd > 0
    both = hit_j & hit_c
    return dict(
        depth_agree_fraction=float(np.mean((hit_j == hit_c) & (np.abs(depth - cd) <= 1e-4))),
        hit_mismatch_fraction=float(np.mean(hit_j != hit_c)),
        max_abs_diff_m=float(np.abs(depth - cd)[both].max()) if both.any() else 0.0,
    )


def run_case(name, m, d, intr, B, chunk, reps, check, max_depth=2.0, seed=0, c_reps=3, poses=None, cull=None):
    import jax
    import jax.numpy as jnp
    from mujoco import mjx
    from arj.sim import camera

    mm, dd = mjx.put_model(m), mjx.put_data(m, d)
    table = camera.geom_table(mm)
    T = camera_poses(B, seed) if poses is None else poses(B, seed)
    xpos = jnp.broadcast_to(jnp.asarray(dd.geom_xpos)[None], (B,) + dd.geom_xpos.shape)
    xmat = jnp.broadcast_to(jnp.asarray(dd.geom_xmat)[None], (B,) + dd.geom_xmat.shape)
    Tj = jnp.asarray(T, jnp.float32)

    cull = dict(CULL if cull is None else cull)

    def f(xpos, xmat, T):
        return camera.render_geoms(table, xpos, xmat, T, intr, max_depth=max_depth, chunk=chunk, **cull)

    t0 = time.perf_counter()
    compiled = jax.jit(f).lower(xpos, xmat, Tj).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    temp = int(getattr(mem, "temp_size_in_bytes", -1)) if mem is not None else -1
    out = compiled(xpos, xmat, Tj)
    jax.block_until_ready(out)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(xpos, xmat, Tj))
        times.append(time.perf_counter() - t0)
    sec = float(np.median(times))
    nc = min(B, check)
    cd, cg, _ = c_render(m, d, T[:nc], intr, max_depth)
    m_exact = m.__copy__()
    m_exact.body_bvhadr[:] = -1  # mj_multiRay without body culling == mj_ray (see module docstring)
    ce, cge, _ = c_render(m_exact, d, T[:nc], intr, max_depth)
    c_secs = [c_render(m, d, T[:nc], intr, max_depth)[2] for _ in range(c_reps)]
    c_sec = float(np.median(c_secs))
    rays = B * intr.width * intr.height
    n_tri = int(table.mesh.n_triangles) if table.mesh is not None else 0
    res = dict(case=name, name=name, triangles=n_tri,
               triangles_in_view_min=int(triangles_in_view(m, d, T, intr).min()) if n_tri else 0,
               width=intr.width, height=intr.height, batch=B, ngeom=len(table.types), chunk=chunk, **cull,
               arj_ms_per_image=1e3 * sec / B, c_ms_per_image=1e3 * c_sec,
               ratio_vs_c=(sec / B) / c_sec, images_per_s=B / sec, compile_s=compile_s,
               bytes_per_ray=temp / rays if temp >= 0 else None, temp_bytes=temp,
               checked_images=nc,
               geom_id_agree_fraction=float(np.mean(np.asarray(out.geom_id[:nc]) == cg)))
    res.update(agreement(np.asarray(out.depth[:nc]), cd))
    res.update({"exact_c_" + k: v for k, v in agreement(np.asarray(out.depth[:nc]), ce).items()})
    res["exact_c_geom_id_agree_fraction"] = float(np.mean(np.asarray(out.geom_id[:nc]) == cge))
    res["c_multiray_vs_exact_c_hit_mismatch_fraction"] = float(np.mean((cd > 0) != (ce > 0)))
    return res


CULL = dict(cull=True, band_rows=None, cull_group=None, cull_cond=False)  # render_geoms' culling arguments (main)


def sweep(clutter, mug, intr, B, chunks, band_rows, groups, conds, reps):
    """images/s of the cluttered and mug scenes (no C, no agreement check) for every chunk x band_rows x
    cull_group x cull_cond, and unculled per chunk: a list of dicts, fastest cluttered first."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx
    from arj.sim import camera

    out = []
    scenes = []
    for name, (m, d) in (("cluttered", clutter), ("mug", mug)):
        mm, dd = mjx.put_model(m), mjx.put_data(m, d)
        scenes.append((name, camera.geom_table(mm),
                       jnp.broadcast_to(jnp.asarray(dd.geom_xpos)[None], (B,) + dd.geom_xpos.shape),
                       jnp.broadcast_to(jnp.asarray(dd.geom_xmat)[None], (B,) + dd.geom_xmat.shape)))
    Tj = jnp.asarray(camera_poses(B, 0), jnp.float32)
    configs = [dict(chunk=c, cull=False) for c in chunks]
    configs += [dict(chunk=c, cull=True, band_rows=b, cull_group=g, cull_cond=k) for c in chunks for b in band_rows
                for g in groups for k in conds]
    for cfg in configs:
        row = dict(cfg)
        for name, table, xpos, xmat in scenes:
            kw = dict(cfg)
            f = jax.jit(lambda xpos, xmat, T: camera.render_geoms(table, xpos, xmat, T, intr, max_depth=2.0, **kw))
            t0 = time.perf_counter()
            comp = f.lower(xpos, xmat, Tj).compile()
            row[name + "_compile_s"] = time.perf_counter() - t0
            jax.block_until_ready(comp(xpos, xmat, Tj))
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                jax.block_until_ready(comp(xpos, xmat, Tj))
                times.append(time.perf_counter() - t0)
            row[name + "_images_per_s"] = B / float(np.median(times))
        print("# sweep", json.dumps(row), file=sys.stderr)
        out.append(row)
    return sorted(out, key=lambda r: -r["cluttered_images_per_s"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gpu", action="store_true", help="GPU throughput mode (batch 1024 @ 320x180, 4096 @ 64x64)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--chunk", type=int, default=None, help="rays per tile (default: camera.default_chunk(): 8192 on CPU, 2**22 on GPU)")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--check", type=int, default=16, help="images per case compared with C")
    ap.add_argument("--no-cull", action="store_true", help="render_geoms(cull=False): every geom on every pixel")
    ap.add_argument("--band-rows", type=int, default=None, help="render_geoms(band_rows=...) (default: its own)")
    ap.add_argument("--cull-group", type=int, default=None, help="render_geoms(cull_group=...) (default: its own)")
    ap.add_argument("--cull-cond", action="store_true", help="render_geoms(cull_cond=True)")
    ap.add_argument("--sweep", action="store_true",
                    help="only time cluttered and mug (no C) over chunks x band rows x cull groups (see --sweep-*)")
    ap.add_argument("--sweep-chunks", default=None, help="comma-separated rays per tile (default: the backend's)")
    ap.add_argument("--sweep-band-rows", default="none,10,12,15,20,30", help="none: render_geoms' default")
    ap.add_argument("--sweep-groups", default="2,4,8")
    ap.add_argument("--sweep-conds", default="0,1", help="render_geoms(cull_cond=...): 0 loops, 1 conditionals")
    args = ap.parse_args(argv)

    import jax
    from arj.jaxcache import enable_compilation_cache
    from arj.geometry import d435
    from arj.sim import camera

    enable_compilation_cache()
    dev = jax.devices()[0]
    clutter = build_scene("cluttered")
    mug = build_scene("mug")
    mesh = build_scene("mesh")
    full, small = d435(320, 180), d435(64, 64)
    CULL.update(cull=not args.no_cull, band_rows=args.band_rows, cull_group=camera.default_cull_group(args.cull_group),
                cull_cond=args.cull_cond)
    if args.sweep:
        ints = lambda a: [None if v == "none" else int(v) for v in a.split(",")]  # noqa: E731
        chunks = ints(args.sweep_chunks) if args.sweep_chunks else [camera.default_chunk()]
        rows = sweep(clutter, mug, full, 1024 if args.gpu else args.batch, chunks, ints(args.sweep_band_rows),
                     ints(args.sweep_groups), [bool(k) for k in ints(args.sweep_conds)], args.reps)
        print(json.dumps(dict(device=dev.platform, device_kind=dev.device_kind, jax=jax.__version__, sweep=rows)))
        return
    nocull = dict(cull=False, band_rows=None, cull_group=None, cull_cond=False)
    if args.gpu:
        chunk = args.chunk or camera.GPU_CHUNK
        top = run_case("cluttered", *clutter, full, 1024, chunk, args.reps, args.check)
        cases = [run_case("mug", *mug, full, 1024, chunk, args.reps, args.check),
                 run_case("cluttered_64x64", *clutter, small, 4096, chunk, args.reps, args.check),
                 run_case("mug_64x64", *mug, small, 4096, chunk, args.reps, args.check),
                 run_case("mesh", *mesh, full, 1024, chunk, args.reps, args.check, poses=look_at_poses),
                 run_case("cluttered_nocull", *clutter, full, 1024, chunk, args.reps, args.check, cull=nocull),
                 run_case("cluttered_cull_cond", *clutter, full, 1024, chunk, args.reps, args.check,
                          cull=dict(CULL, cull_cond=not CULL["cull_cond"]))]
    else:
        chunk = args.chunk or camera.DEFAULT_CHUNK
        top = run_case("cluttered", *clutter, full, args.batch, chunk, args.reps, args.check)
        cases = [run_case("mug", *mug, full, args.batch, chunk, args.reps, args.check),
                 run_case("cluttered_b1", *clutter, full, 1, chunk, args.reps, 1),
                 run_case("mesh", *mesh, full, args.batch, chunk, args.reps, args.check, poses=look_at_poses),
                 run_case("cluttered_nocull", *clutter, full, args.batch, chunk, args.reps, args.check, cull=nocull)]
    for c in [top] + cases:
        print(f"# {c['case']:>16} {c['width']}x{c['height']} B={c['batch']:5d}: {c['arj_ms_per_image']:.3f} ms/img "
              f"({c['images_per_s']:.0f} img/s), C {c['c_ms_per_image']:.3f} ms/img, ratio {c['ratio_vs_c']:.3f}, "
              f"{c['bytes_per_ray']:.2f} B/ray, agree {c['depth_agree_fraction']:.5f}", file=sys.stderr)
    result = dict(top)
    result.update(device=dev.platform, device_kind=dev.device_kind, jax=jax.__version__,
                  cpu_count=os.cpu_count(), load_avg_1m=os.getloadavg()[0], cases=cases)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
