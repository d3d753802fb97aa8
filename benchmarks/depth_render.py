"""Benchmark: arj.sim.camera.render_depth against MuJoCo C's mj_multiRay, same scenes, same rays, same run.

Scenes: the mug of ``arj.sim.objects`` on the table (22 geoms) and a cluttered scene (mug + 14 distractors +
table, 37 geoms), 320 x 180 D435 views from 0.3-0.55 m above the table, tilted up to ~20 deg.

CPU (default): batch 16 (top level: cluttered) and the mug at batch 16 in ``cases``; C is a loop of
``mj_multiRay`` over the same images. ``bytes_per_ray`` = XLA temporaries of the compiled render
(``memory_analysis().temp_size_in_bytes``) / rays.

``--gpu``: images/s at batch 1024 for 320 x 180 and at batch 4096 for 64 x 64 on ``jax.devices()[0]``;
agreement with C is checked on the first ``--check`` images of each batch (C runs on the host CPU), and C's
per-image time is measured on those.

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


def build_scene(kind: str, seed: int = 0):
    import mujoco

    spec = mujoco.MjSpec()
    try:
        from arj.sim import objects
        mat = objects.add_material(spec, (0.6, 0.55, 0.5, 1.0))
        spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.5, 0.5, 0.01], material=mat)
        objects.add_object(spec, "mug", prefix="mug")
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


def run_case(name, m, d, intr, B, chunk, reps, check, max_depth=2.0, seed=0, c_reps=3):
    import jax
    import jax.numpy as jnp
    from mujoco import mjx
    from arj.sim import camera

    mm, dd = mjx.put_model(m), mjx.put_data(m, d)
    table = camera.geom_table(mm)
    T = camera_poses(B, seed)
    xpos = jnp.broadcast_to(jnp.asarray(dd.geom_xpos)[None], (B,) + dd.geom_xpos.shape)
    xmat = jnp.broadcast_to(jnp.asarray(dd.geom_xmat)[None], (B,) + dd.geom_xmat.shape)
    Tj = jnp.asarray(T, jnp.float32)

    def f(xpos, xmat, T):
        return camera.render_geoms(table, xpos, xmat, T, intr, max_depth=max_depth, chunk=chunk)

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
    res = dict(case=name, width=intr.width, height=intr.height, batch=B, ngeom=len(table.types), chunk=chunk,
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gpu", action="store_true", help="GPU throughput mode (batch 1024 @ 320x180, 4096 @ 64x64)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--chunk", type=int, default=None, help="rays per tile (default: camera.default_chunk(): 8192 on CPU, 2**22 on GPU)")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--check", type=int, default=16, help="images per case compared with C")
    args = ap.parse_args(argv)

    import jax
    from arj.jaxcache import enable_compilation_cache
    from arj.geometry import d435
    from arj.sim import camera

    enable_compilation_cache()
    dev = jax.devices()[0]
    clutter = build_scene("cluttered")
    mug = build_scene("mug")
    full, small = d435(320, 180), d435(64, 64)
    if args.gpu:
        chunk = args.chunk or camera.GPU_CHUNK
        top = run_case("cluttered", *clutter, full, 1024, chunk, args.reps, args.check)
        cases = [run_case("mug", *mug, full, 1024, chunk, args.reps, args.check),
                 run_case("cluttered_64x64", *clutter, small, 4096, chunk, args.reps, args.check),
                 run_case("mug_64x64", *mug, small, 4096, chunk, args.reps, args.check)]
    else:
        chunk = args.chunk or camera.DEFAULT_CHUNK
        top = run_case("cluttered", *clutter, full, args.batch, chunk, args.reps, args.check)
        cases = [run_case("mug", *mug, full, args.batch, chunk, args.reps, args.check),
                 run_case("cluttered_b1", *clutter, full, 1, chunk, args.reps, 1)]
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
