"""Layer 2: clutter -- distractor objects on the table of a scene, and where to put them (docs/clutter.md).

``arj.sim.make_scene(object_name, distractors=N, target_copy=False)`` adds N distractor bodies to the ONE model
(``add_clutter``); their poses are per-scene state (mocap bodies: ``mocap_pos`` / ``mocap_quat``), so a batch of
live scenes with different clutter is still a vmapped ``mjx.Data`` over one ``mjx.Model``. A scene built with N
distractors serves every count 0..N: the distractors not used in a scene are PARKED at x = y = ``PARK`` m, far
outside the workspace and beyond the depth camera's 10 m range (invisible, and they touch nothing).

The distractors (kinds, in the order they are added; sizes drawn from ``numpy.random.default_rng(seed)`` at
build time, so the model depends on (object, N, seed, target_copy) only):

* ``block``: a box of the target's footprint rectangle and height, each scaled by 0.75-1.0 (footprint half
  sides capped at 12 cm): similar in size to the target, different in shape;
* a library object of ``LIBRARY`` other than the target (can, peg, mug, button, camera, kettle, shoe in that
  order): every visible geom of the built-in object, fixed on one body;
* ``box``: a random box, half sides 2-5 cm, 3-10 cm tall.

Kind k of the N is ``block`` for k = 0, 3, 6, ..., a library object for k = 1, 4, 7, ... and ``box`` for k = 2,
5, 8, ... With ``target_copy`` one more body is added last: an identical copy of the target (its visible
geoms, meshes included), for the refusal of two alike placements.

Every distractor is visual only (contype = conaffinity = 0: ray-cast by ``arj.sim.camera``, never collided --
as every other distractor of arj and the mug's staves; a real robot's gripper would push them). Each is
recorded as an ``arj.sim.objects.DistractorInfo`` with ``shape = "clutter:<kind>"`` (``"clutter:copy"`` for
the copy), ``size = (hx, hy, height)`` -- the half extents of its footprint rectangle in its own frame and its
height (m) --, ``z = 0`` (the body origin is on the table; its geoms sit above it) and ``radius = hypot(hx,
hy)``. ``distractor_half_extents`` gives the footprint of any ``DistractorInfo`` (the small random ones of
``arj.sim.objects.add_distractors`` too).

``sample_clutter`` places the distractors of K live scenes at once (jitted, vmapped over scenes, one
``lax.scan`` over the distractors): footprint rectangles that do not overlap the target's or each other's, at
least ``clearance`` m apart (the separating-axis gap of the two rectangles), inside the workspace; a fraction
``touching`` of them is placed abutting the target's footprint (gap 0). A distractor that finds no free spot in
``tries`` candidates is parked (reported by ``is_parked``).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from arj.config import check_fields, field
from arj.sim.catalog import add_object, check_name, object_info
from arj.sim.objects import GROUP_DISTRACTOR, DistractorInfo, add_material

__all__ = ["ClutterConfig", "PARK", "LIBRARY", "MAX_DISTRACTORS", "clutter_kinds", "add_clutter",
           "distractor_half_extents", "footprint_gap", "sample_clutter", "parked_poses", "is_parked", "clutter_mask"]

PARK = 1.0e3            # m: x = y = PARK parks a distractor (outside every view: the camera's range is 10 m)
MAX_DISTRACTORS = 12    # make_scene(distractors=...) accepts 0..MAX_DISTRACTORS
LIBRARY = ("can", "peg", "mug", "button", "camera", "kettle", "shoe")   # library distractors, in this order
BLOCK_MAX_HALF = 0.12   # m, cap of a block's footprint half sides
_PREFIX = "clutter"


@dataclasses.dataclass(frozen=True)
class ClutterConfig:
    """How a study's live scenes are cluttered (frozen, validated, hashable); the align-and-repeat studies nest it
    as ``clutter`` next to their ``distractors`` count(s).

    target_copy: every live scene also holds an identical copy of the target (``make_scene(target_copy=True)``,
      placed first): what the refusal of two alike placements is for -- such scenes should all be refused.
    clearance: m, the least gap between two placed footprint rectangles (``sample_clutter``).
    touching: fraction of the distractors placed against the target's footprint (gap 0).
    tries: candidate spots per distractor before it is parked (reported per scene as placed / parked).
    """

    target_copy: bool = field(False, help="every live scene also holds an identical copy of the target "
                                          "(should be refused)")
    clearance: float = field(0.01, ge=0.0, le=0.2, help="m, least gap between placed footprints")
    touching: float = field(0.25, ge=0.0, le=1.0, help="fraction of the distractors put against the target")
    tries: int = field(64, ge=1, le=4096, help="candidate spots per distractor before it is parked")

    def __post_init__(self):
        check_fields(self)


def clutter_kinds(object_name: str, n: int) -> tuple:
    """The kinds of the ``n`` distractors of a scene of ``object_name`` (without the copy): ``"block"``,
    ``"box"`` or a ``LIBRARY`` object name (never the target itself), in the order ``add_clutter`` adds them."""
    _check_count(n)
    lib = [o for o in LIBRARY if o != object_name]
    out = []
    for k in range(int(n)):
        out.append(("block", lib[(k // 3) % len(lib)], "box")[k % 3])
    return tuple(out)


def _check_count(n):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= MAX_DISTRACTORS:
        raise ValueError(f"distractors={n!r}: expected an integer number of distractors in 0..{MAX_DISTRACTORS}")


def _quat_of(xmat) -> list:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(xmat, np.float64).reshape(9))
    return q.tolist()


@functools.lru_cache(maxsize=None)
def _flat_geoms(name: str) -> tuple:
    """The visible geoms of object ``name`` posed at the origin with yaw 0 (its joints at their rest values),
    in the object frame: ``(type, size, pos, quat, rgba, mesh)`` with ``mesh`` None or ``(verts, faces)``
    of the compiled mesh. Cached per name (a mesh file is read once per process)."""
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.01],
                            material=add_material(spec, (0.5, 0.5, 0.5, 1.0)))
    add_object(spec, name, prefix="src")
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    out = []
    for g in range(1, m.ngeom):
        if m.geom_rgba[g, 3] <= 0.0:     # invisible (a mesh object's support hull): the camera skips it too
            continue
        mesh = None
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            i = int(m.geom_dataid[g])
            va, vn = int(m.mesh_vertadr[i]), int(m.mesh_vertnum[i])
            fa, fn = int(m.mesh_faceadr[i]), int(m.mesh_facenum[i])
            mesh = (np.array(m.mesh_vert[va:va + vn], np.float64), np.array(m.mesh_face[fa:fa + fn], np.int64))
        out.append((int(m.geom_type[g]), tuple(float(v) for v in m.geom_size[g]),
                    tuple(float(v) for v in d.geom_xpos[g]), tuple(_quat_of(d.geom_xmat[g])),
                    tuple(float(v) for v in m.geom_rgba[g]), mesh))
    return tuple(out)


def _add_flat(spec, body, name: str, tag: str) -> None:
    for j, (gtype, size, pos, quat, rgba, mesh) in enumerate(_flat_geoms(name)):
        kw = {}
        if mesh is not None:
            mname = f"{tag}_mesh{j}"
            ms = spec.add_mesh(name=mname, uservert=mesh[0].ravel().tolist(), userface=mesh[1].ravel().tolist())
            ms.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
            kw = dict(meshname=mname, density=0.0)
        body.add_geom(name=f"{tag}_g{j}", type=mujoco.mjtGeom(gtype), size=list(size), pos=list(pos),
                      quat=list(quat), rgba=list(rgba), material=add_material(spec, rgba), group=GROUP_DISTRACTOR,
                      contype=0, conaffinity=0, **kw)


def add_clutter(spec: mujoco.MjSpec, object_name: str, n: int, *, seed: int = 0, target_copy: bool = False,
                prefix: str = _PREFIX) -> tuple:
    """Add the ``n`` distractors of a scene of ``object_name`` (``clutter_kinds``), plus an identical copy of
    the target when ``target_copy``, as mocap bodies ``<prefix><k>`` under the world body of ``spec``, parked
    at (``PARK``, ``PARK``, 0). Sizes are drawn from ``numpy.random.default_rng(seed)``. Returns a tuple of
    ``DistractorInfo`` (see the module docstring); ValueError for a bad ``n``, ``seed`` or object name."""
    check_name(object_name)
    _check_count(n)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed={seed!r}: expected a non-negative integer seed for the distractor sizes")
    if not isinstance(target_copy, (bool, np.bool_)):
        raise ValueError(f"target_copy={target_copy!r}: expected True or False")
    target = object_info(object_name)
    rng = np.random.default_rng(int(seed))
    kinds = list(clutter_kinds(object_name, n)) + (["copy"] if target_copy else [])
    out = []
    for k, kind in enumerate(kinds):
        tag = f"{prefix}{k}"
        body = spec.worldbody.add_body(name=tag, mocap=True, pos=[PARK, PARK, 0.0])
        if kind in ("block", "box"):
            if kind == "block":
                hx, hy = (min(BLOCK_MAX_HALF, float(v) * float(rng.uniform(0.75, 1.0))) for v in target.half_extents)
                h = float(np.clip(target.height * rng.uniform(0.75, 1.0), 0.02, 0.25))
            else:
                hx, hy = (float(v) for v in rng.uniform(0.02, 0.05, 2))
                h = float(rng.uniform(0.03, 0.10))
            rgba = (*(float(c) for c in rng.uniform(0.1, 0.95, 3)), 1.0)
            body.add_geom(name=f"{tag}_g0", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, h / 2.0],
                          pos=[0.0, 0.0, h / 2.0], rgba=list(rgba), material=add_material(spec, rgba),
                          group=GROUP_DISTRACTOR, contype=0, conaffinity=0)
        else:
            src = object_name if kind == "copy" else kind
            info = target if kind == "copy" else object_info(kind)
            _add_flat(spec, body, src, tag)
            (hx, hy), h = info.half_extents, info.height
        out.append(DistractorInfo(body=tag, shape=f"clutter:{kind}", size=(float(hx), float(hy), float(h)),
                                  z=0.0, radius=float(math.hypot(hx, hy))))
    return tuple(out)


def distractor_half_extents(d: DistractorInfo) -> tuple:
    """(hx, hy) m: half extents of distractor ``d``'s footprint rectangle in its own frame (yaw 0). A clutter
    distractor's are ``d.size[:2]``; for the small random ones of ``add_distractors``: a sphere (r, r), a box
    its half sizes, a capsule lying along x (r + half length, r)."""
    if d.shape.startswith("clutter:") or d.shape == "box":
        return float(d.size[0]), float(d.size[1])
    if d.shape == "sphere":
        return float(d.size[0]), float(d.size[0])
    if d.shape == "capsule":
        return float(d.size[0] + d.size[1]), float(d.size[0])
    raise ValueError(f"distractor {d.body!r} has shape={d.shape!r}: expected 'sphere', 'box', 'capsule' or "
                     "'clutter:<kind>'")


def footprint_gap(c_a, yaw_a, h_a, c_b, yaw_b, h_b):
    """Separating-axis gap (m) between two footprint rectangles: centres ``c`` float[..., 2] (m), yaws
    float[...] (rad), half extents ``h`` float[..., 2] (m, in each rectangle's own frame). The largest gap
    between the two rectangles' projections on their four edge normals: > 0 when they are apart (and then a
    lower bound of their Euclidean distance), 0 when they touch, < 0 when they overlap. Broadcasts; jittable."""
    c_a, c_b = jnp.asarray(c_a, jnp.float32), jnp.asarray(c_b, jnp.float32)
    h_a, h_b = jnp.asarray(h_a, jnp.float32), jnp.asarray(h_b, jnp.float32)
    yaw_a, yaw_b = jnp.asarray(yaw_a, jnp.float32), jnp.asarray(yaw_b, jnp.float32)

    def axes(yaw):
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        return jnp.stack([c, s], -1), jnp.stack([-s, c], -1)

    ax, ay = axes(yaw_a)
    bx, by = axes(yaw_b)
    d = c_b - c_a
    gaps = []
    for u in (ax, ay, bx, by):
        ra = h_a[..., 0] * jnp.abs(jnp.sum(ax * u, -1)) + h_a[..., 1] * jnp.abs(jnp.sum(ay * u, -1))
        rb = h_b[..., 0] * jnp.abs(jnp.sum(bx * u, -1)) + h_b[..., 1] * jnp.abs(jnp.sum(by * u, -1))
        gaps.append(jnp.abs(jnp.sum(d * u, -1)) - ra - rb)
    return jnp.max(jnp.stack(gaps, -1), -1)


def _world_extents(h, yaw):
    c, s = jnp.abs(jnp.cos(yaw)), jnp.abs(jnp.sin(yaw))
    return c * h[..., 0] + s * h[..., 1], s * h[..., 0] + c * h[..., 1]


def parked_poses(k: int, n: int):
    """float32[k, n, 3] distractor poses that park all ``n`` distractors of ``k`` scenes."""
    return jnp.broadcast_to(jnp.asarray([PARK, PARK, 0.0], jnp.float32), (int(k), int(n), 3))


def is_parked(poses):
    """bool[...] per distractor pose float[..., 3]: parked (outside the table: |x| or |y| >= PARK / 2)."""
    p = jnp.asarray(poses)
    return (jnp.abs(p[..., 0]) >= PARK / 2) | (jnp.abs(p[..., 1]) >= PARK / 2)


@functools.partial(jax.jit, static_argnames=("tries", "bisect"))
def _sample(key, obj_poses, obj_half, dis_half, active, touch, clearance, half_ws, order, *, tries, bisect):
    N = dis_half.shape[0]

    def scene(key, op):
        oc, oyaw = op[:2], op[2]

        def place(carry, i):
            cs, yaws, placed = carry
            k = jax.random.fold_in(key, i)
            k_yaw, k_xy, k_dir = jax.random.split(k, 3)
            h = dis_half[i]
            yaw = jax.random.uniform(k_yaw, (tries,), jnp.float32, -math.pi, math.pi)
            ex, ey = _world_extents(h[None], yaw)
            free = jax.random.uniform(k_xy, (tries, 2), jnp.float32, -1.0, 1.0) \
                * jnp.stack([half_ws - ex, half_ws - ey], -1)
            # abutting the target: along a random direction, the distance at which the gap closes (bisection)
            phi = jax.random.uniform(k_dir, (tries,), jnp.float32, -math.pi, math.pi)
            u = jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1)
            hi0 = jnp.full((tries,), jnp.sqrt(jnp.sum(obj_half ** 2)) + jnp.sqrt(jnp.sum(h ** 2)) + 1e-3)

            def step(_, lohi):
                lo, hi = lohi
                mid = 0.5 * (lo + hi)
                g = footprint_gap(oc, oyaw, obj_half, oc + mid[:, None] * u, yaw, h)
                return jnp.where(g >= 0, lo, mid), jnp.where(g >= 0, mid, hi)

            _, t = jax.lax.fori_loop(0, bisect, step, (jnp.zeros((tries,)), hi0))
            abut = oc + t[:, None] * u
            cand = jnp.where(touch[i], abut, free)
            ex, ey = _world_extents(h[None], yaw)
            inside = (jnp.abs(cand[:, 0]) + ex <= half_ws) & (jnp.abs(cand[:, 1]) + ey <= half_ws)
            g_obj = footprint_gap(oc, oyaw, obj_half, cand, yaw, h)
            ok_obj = jnp.where(touch[i], g_obj >= -1e-5, g_obj >= clearance)
            g_oth = footprint_gap(cs[None], yaws[None], dis_half[None], cand[:, None], yaw[:, None], h)  # [tries, N]
            ok_oth = jnp.all((g_oth >= clearance) | ~placed[None], axis=1)
            ok = inside & ok_obj & ok_oth & active[i]
            j = jnp.argmax(ok)
            got = ok[j]
            c_i = jnp.where(got, cand[j], jnp.float32(PARK))
            yaw_i = jnp.where(got, yaw[j], 0.0)
            carry = (cs.at[i].set(c_i), yaws.at[i].set(yaw_i), placed.at[i].set(got))
            return carry, jnp.concatenate([c_i, yaw_i[None]])

        init = (jnp.full((N, 2), PARK, jnp.float32), jnp.zeros((N,), jnp.float32), jnp.zeros((N,), bool))
        _, poses = jax.lax.scan(place, init, order)
        return jnp.zeros((N, 3), jnp.float32).at[order].set(poses)

    keys = jax.random.split(key, obj_poses.shape[0])
    return jax.vmap(scene)(keys, obj_poses)


def sample_clutter(key, scene, object_poses, active: int | None = None, *, copy: bool = False,
                   clearance: float = 0.01, touching: float = 0.25, tries: int = 64):
    """Distractor poses float32[K, N, 3] = (x, y, yaw) (m, m, rad) for K live scenes, from ``key``.

    Args:
      key: a PRNG key (deterministic per key).
      scene: an ``arj.sim.Scene`` (or its ``SceneInfo``) with N distractors (``make_scene(distractors=...)``).
      object_poses: float[K, 3] the target's pose (x, y, yaw) per scene (e.g. ``sample_live_poses``).
      active: how many of the scene's non-copy distractors are placed (the first ``active``; default all); the
        others are parked (``PARK``), so one model serves 0..N.
      copy: also place the scene's identical copy of the target (``make_scene(target_copy=True)``); else it is
        parked.
      clearance: m, the least separating-axis gap (``footprint_gap``) between two placed footprint rectangles.
      touching: fraction in [0, 1] of the placed non-copy distractors (the first ``round(touching * active)``)
        put against the target's footprint (gap 0 to the target, ``clearance`` to the others).
      tries: candidate spots per distractor; one that fits none of them is parked (``is_parked``).
    Placement is sequential (each distractor avoids the target and the ones placed before it; the copy is
    placed first) and every placed footprint lies inside the workspace. Raises ValueError for bad arguments
    (naming them).
    """
    info = getattr(scene, "info", scene)
    dis = tuple(info.distractors)
    op = jnp.asarray(object_poses, jnp.float32)
    if op.ndim != 2 or op.shape[1] != 3 or op.shape[0] < 1:
        raise ValueError(f"object_poses.shape={tuple(op.shape)}: expected (K, 3) target poses (x, y, yaw), K >= 1")
    is_copy = np.array([d.shape == "clutter:copy" for d in dis], bool)
    n_plain = int((~is_copy).sum())
    if active is None:
        active = n_plain
    if isinstance(active, bool) or not isinstance(active, (int, np.integer)) or not 0 <= active <= n_plain:
        raise ValueError(f"active={active!r}: expected an integer in 0..{n_plain} (the scene's non-copy "
                         "distractors)")
    if not isinstance(copy, (bool, np.bool_)):
        raise ValueError(f"copy={copy!r}: expected True or False")
    if copy and not is_copy.any():
        raise ValueError("copy=True: the scene has no copy of the target (build it with "
                         "make_scene(..., target_copy=True))")
    for name, v, lo, hi in (("clearance", clearance, 0.0, 1.0), ("touching", touching, 0.0, 1.0)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not lo <= float(v) <= hi:
            raise ValueError(f"{name}={v!r}: expected a number in [{lo}, {hi}]")
    if isinstance(tries, bool) or not isinstance(tries, (int, np.integer)) or tries < 1:
        raise ValueError(f"tries={tries!r}: expected a positive integer")
    K = op.shape[0]
    if not dis:
        return jnp.zeros((K, 0, 3), jnp.float32)
    order = np.cumsum(~is_copy) - 1                    # index among the non-copy distractors
    act = np.where(is_copy, bool(copy), (~is_copy) & (order < active))
    n_touch = int(math.floor(float(touching) * int(active) + 0.5))
    touch = (~is_copy) & (order < n_touch)
    halves = jnp.asarray([distractor_half_extents(d) for d in dis], jnp.float32)
    order = np.concatenate([np.nonzero(is_copy)[0], np.nonzero(~is_copy)[0]])   # the copy first
    return _sample(key, op, jnp.asarray(info.object.half_extents, jnp.float32), halves, jnp.asarray(act),
                   jnp.asarray(touch), jnp.float32(clearance), jnp.float32(info.workspace / 2.0),
                   jnp.asarray(order, jnp.int32), tries=int(tries), bisect=24)


def clutter_mask(scene, active: int, copy: bool = False) -> np.ndarray:
    """bool[N]: which of the scene's distractors ``sample_clutter(..., active, copy=copy)`` may place."""
    info = getattr(scene, "info", scene)
    is_copy = np.array([d.shape == "clutter:copy" for d in info.distractors], bool)
    order = np.cumsum(~is_copy) - 1
    return np.where(is_copy, bool(copy), order < int(active))
