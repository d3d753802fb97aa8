"""Layer 2: batched pure-JAX depth camera over an MJX (or MuJoCo) model.

``render_depth`` casts one ray through every pixel centre of a pinhole camera (OpenCV frame: x right,
y down, z along the optical axis) against the model's geoms and returns the z-depth, the geom id and a
flat-shaded grey / colour image. It reproduces MuJoCo C's ``mj_ray`` / ``mj_multiRay`` geometry
(``engine_ray.c``) for the geom types arj builds scenes from:

* plane  -- one-sided (hit only from its +z side, as in C); finite where ``size[0]``/``size[1]`` > 0
  (``|x| <= size[0]``, ``|y| <= size[1]`` in the plane frame), infinite along an axis whose size is <= 0;
* sphere, capsule, box, ellipsoid, cylinder -- closed surfaces; from inside one, the exit point is returned,
  as in C (a cylinder: round side and both flat caps);
* mesh -- the mesh's triangles (``mesh_vert`` / ``mesh_face`` in the geom frame), both faces of each, nearest
  hit, as C's ``mj_rayMesh``; cast by ``arj.sim.meshcast`` (a rasteriser whose coverage test is the exact
  ray-triangle test, see below) and merged with the analytic hits.

Height fields and SDF geoms are refused with a ``ValueError`` naming the geom (mask them out with
``geom_mask`` if they need not be seen). Like C, geoms whose colour alpha is 0 (material alpha where the
geom has a material) are invisible to rays.

Agreement with C: on the scenes of ``tests/test_camera.py`` and ``benchmarks/depth_render.py`` (meshes and
cylinders included) depth agrees with ``mj_ray`` to ~1e-5 m on every pixel. Stock ``mj_multiRay`` (MuJoCo
4.0.1) differs on a few pixels of bodies whose inertial frame is rotated: it culls a body by a bounding sphere
centred at ``bvh_aabb[:3] + xipos`` without rotating that inertial-frame offset, and so misses real hits there.

How it is fast (see issue 3): the per-pixel computation for (up to ``GEOMS_PER_KERNEL``) geoms of a tile
of pixels is one XLA elementwise fusion. Every per-image, per-geom quantity (the geom-local ray origin and the 3x3 map
from the camera-frame pixel direction ``(x, y, 1)`` to the geom-local direction) is computed once
outside the pixel loop, so per pixel and geom only a few fused multiply-adds, one divide (and one square
root per quadric surface) remain; every divide and square root has exactly one user, so XLA never
materialises a full-size intermediate. The box slab test compares fractions by cross-multiplication;
sphere and capsule discriminants are written as ``A r^2 - |D x P|^2`` (no float32 cancellation at the
silhouette); the nearest hit's depth and its geom index are packed into one int32 (depth bits with the
low ``id_bits`` bits replaced by the index) so a single min-reduction over geoms finds both. The packing
costs at most ``2**(id_bits-1)`` float32 ulps of depth (about 2e-6 m at 1 m for 32 geoms). Tiles of
``chunk`` rays are iterated with ``lax.map`` so XLA temporaries stay bounded (a few bytes per ray).

Culling (issue 19; ``cull=True``, the default): pass 1 runs per band of ``band_rows`` image rows (a CPU
tile's 20 rows; 12 rows of whole-image GPU tiles) over only the primitive geoms that may reach the band. Per image, each geom's box in its own frame
(sphere (r, r, r), capsule (r, r, h + r), cylinder (r, r, h), ellipsoid and box ``size``, finite plane
(sx, sy, 0)) is projected by its 8 corners into a pixel rectangle, widened by ``CULL_MARGIN_PX``; a geom with
every corner behind the camera plane is culled everywhere, one with some corner behind or within ``CULL_NEAR``
of it, an infinite plane, or NaN nowhere. Per band and type the candidates come first among that type's geoms,
their parameters are gathered into the band's slots, and a tile casts only as many groups of ``cull_group``
slots of each type as its band with the most candidates of that type needs (a ``lax.fori_loop`` of
data-dependent length, one fused kernel per step): every candidate is cast, and a non-candidate in a slot is
cast exactly too, so the result is the same caster's without culling, bit for bit. Whole-image tiles take the
bands sorted by their number of candidates, so that a tile's bands need about the same number of slots
(otherwise every tile holds some band through the middle of the scene); decoding gathers each tile's bands
back (the mesh pass takes the packed image put back in order). ``cull=False`` is the unculled caster
(``_tile_packed``; other kernels, so float32 rounding may differ in the last packed bit).

Meshes (``arj.sim.meshcast``, docs/simulation.md): the triangles of every mesh geom are gathered once per
model into ``GeomTable.mesh``. Per image, every triangle is moved to the camera frame and its pixel bounding
box cut into ``stamp x stamp`` blocks; each block's pixels are tested with three edge functions (the planes
through the camera centre and each edge, shared by the two triangles of an edge, so no ray slips between
them) and the depth ``n . (v0 - o) / n . r``; the hits, packed like the analytic ones, are min-scattered into
the image that already holds the primitive hits, ``slots`` blocks per image per ``lax.while_loop`` step until
every block is done (no triangle is ever dropped). For a closed, consistently wound mesh seen from outside
its bounding box only the triangles facing the camera are rasterised (the nearest hit is always one of
them). All of it is traced JAX, batched over images (``mesh_images`` at a time): nothing per pixel runs on
the host.

Shading: ``gray`` = Rec.601 luma of the geom colour (``geom_rgba``, or the material's ``mat_rgba`` when
the geom has a material and the default geom colour), times ``ambient + (1 - ambient) * max(0, -n . L)``
when a world-frame light direction ``light`` (the direction the light travels) is given, else flat
(times 1); a mesh pixel's normal is its triangle's (outward for a closed mesh, else towards the camera).
``rgb`` is the same with the colour's r, g, b. Pixels with no hit are 0 in every output
except ``geom_id`` (-1).
"""
from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from arj.geometry import DEFAULT_MAX_DEPTH, Intrinsics, check_finite, check_intrinsics, einsum
from arj.parallel import commit_to_one_device
from arj.sim import meshcast

__all__ = ["DepthRender", "GeomTable", "geom_table", "render_depth", "render_depth_scenes",
           "render_geoms", "default_chunk", "DEFAULT_CHUNK", "GPU_CHUNK",
           "PLANE", "SPHERE", "CAPSULE", "ELLIPSOID", "CYLINDER", "BOX", "MESH", "SUPPORTED_TYPES",
           "MESH_STAMP", "MESH_SLOTS", "BAND_ROWS", "CULL_GROUP", "GPU_CULL_GROUP", "default_cull_group"]

# mjtGeom values
PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH, SDF = 0, 1, 2, 3, 4, 5, 6, 7, 8
SUPPORTED_TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH)
_TYPE_NAMES = {0: "plane", 1: "hfield", 2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder",
               6: "box", 7: "mesh", 8: "sdf"}
_DEFAULT_GEOM_RGBA = (0.5, 0.5, 0.5, 1.0)
_MISS = np.int32(np.iinfo(np.int32).max)
DEFAULT_CHUNK = 8192  # rays per tile on CPU (a few rows of a 320 x 180 image)
# rays per tile on GPUs: on one H100 at batch 1024 x 320 x 180, 2**22 gave 117,600 mug images/s against
# 92,200 at 2**24 and 78,000 at 2**26 (cluttered scene: 88,500 / 68,900 / 58,800), with 5-7 bytes of XLA
# temporaries per ray against 39-70; 8192 would run the tile loop ~7,000 times.
GPU_CHUNK = 1 << 22
DEFAULT_AMBIENT = 0.3
GEOMS_PER_KERNEL = 16  # geoms fused into one kernel; the running packed minimum chains the kernels of a tile
MESH_STAMP = 4  # pixels: triangles are rasterised in blocks of MESH_STAMP x MESH_STAMP pixels (arj.sim.meshcast)
MESH_SLOTS = 4096  # blocks per image per step of the mesh raster loop
# image rows per culling band of whole-image tiles (GPU): a model of the benchmark's bands put 10-12 ahead of 20
# (fewer candidates per band); on the 2-core CPU bands of 10, 12 and 20 rows ran alike
BAND_ROWS = 12
# geoms of one type per kernel of the culled caster (CPU, GPU): a kernel casts this many geoms, of which some
# may be culled in the band; on the 2-core CPU 2 was faster than 1, 3, 4 and 8 (cluttered scene, batch 16)
CULL_GROUP = 2
GPU_CULL_GROUP = 4


def default_chunk(chunk=None) -> int:
    """Rays per tile: ``chunk`` itself, or (None) ``DEFAULT_CHUNK`` on the CPU backend and ``GPU_CHUNK``
    on any other (GPU) backend."""
    if chunk is None:
        return DEFAULT_CHUNK if jax.default_backend() == "cpu" else GPU_CHUNK
    return chunk


def default_cull_group(cull_group=None) -> int:
    """Geoms per kernel of the culled caster: ``cull_group`` itself, or (None) ``CULL_GROUP`` on the CPU
    backend and ``GPU_CULL_GROUP`` on any other."""
    if cull_group is None:
        return CULL_GROUP if jax.default_backend() == "cpu" else GPU_CULL_GROUP
    return cull_group


class DepthRender(NamedTuple):
    """One rendered batch.

    depth: float32[B, H, W] z-depth in meters in the OpenCV camera frame; 0.0 where the ray hits nothing
      within ``max_depth`` (``arj.geometry`` reads 0 as "no reading").
    geom_id: int32[B, H, W] MuJoCo geom id of the nearest hit; -1 where there is none.
    gray: float32[B, H, W] in [0, 1], luma of the hit geom's colour (times a Lambert term if a light was
      given); 0 where there is no hit.
    rgb: float32[B, H, W, 3] in [0, 1], the same shading in colour; ``None`` unless ``with_rgb=True``.
    """

    depth: jax.Array
    geom_id: jax.Array
    gray: jax.Array
    rgb: jax.Array | None


class GeomTable(NamedTuple):
    """Static per-model geometry of the geoms a camera can see, extracted once from a model.

    ids: int32[G] MuJoCo geom ids (numpy, static); types: tuple of G mjtGeom ints (static);
    size: float32[G, 3] geom sizes in meters; rgba: float32[G, 4] colours in [0, 1];
    mesh: ``arj.sim.meshcast.MeshTable`` of the mesh geoms among them (their triangles, built once per
    model), or None when there is none with triangles.
    """

    ids: np.ndarray
    types: tuple
    size: jax.Array
    rgba: jax.Array
    mesh: meshcast.MeshTable | None = None


class _Static(NamedTuple):
    types: tuple
    ids: tuple
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    imgs_per_tile: int
    rows_per_tile: int
    max_depth: float
    with_rgb: bool
    shaded: bool
    ambient: float
    mesh: meshcast.MeshTable | None = None  # the table's MeshTable without its arrays (static ranges)
    stamp: int = MESH_STAMP
    slots: int = MESH_SLOTS
    mesh_images: int = 1  # images rasterised together (one lax.map step)
    cull: bool = False  # pass 1 per band of rows over the geoms that may reach it (_cast_bands)
    band_rows: int = 0  # rows per culling band (divides height)
    bands_per_tile: int = 1
    cull_group: int = CULL_GROUP  # slots per kernel of the culled caster
    cull_margin: float = 1.0  # pixels added around a geom's screen rectangle (CULL_MARGIN_PX)
    cull_cond: bool = False  # slot groups as lax.cond chains instead of lax.fori_loops


# ----------------------------------------------------------------------------------------------------------
# Model -> geometry table
# ----------------------------------------------------------------------------------------------------------
def _np(x):
    return np.asarray(x)


def geom_table(model, geom_mask=None, geomgroup: Sequence[bool] | None = None) -> GeomTable:
    """The geoms of ``model`` (``mjx.Model`` or ``mujoco.MjModel``) that rays may hit.

    A geom is kept when it is visible to MuJoCo's rays (colour alpha != 0, see module docstring), and
    ``geom_mask[g]`` (bool[ngeom], None = all) is True, and its group ``g`` has ``geomgroup[g]`` True
    (sequence of 6 bools as in ``mj_ray``; None = all groups).
    Mesh geoms bring their triangles (``mesh_vert`` / ``mesh_face``) into ``GeomTable.mesh``.
    Raises ``ValueError`` for a kept geom whose type the caster does not handle (hfield, sdf).
    """
    gtype = _np(model.geom_type).astype(np.int64)
    ngeom = int(gtype.shape[0])
    keep = np.ones(ngeom, bool)
    if geom_mask is not None:
        mask = np.asarray(geom_mask)
        if mask.shape != (ngeom,) or mask.dtype != np.bool_:
            raise ValueError(f"geom_mask has shape {mask.shape} and dtype {mask.dtype}: expected bool[{ngeom}]")
        keep &= mask
    if geomgroup is not None:
        gg = np.asarray(geomgroup).astype(bool)
        if gg.shape != (6,):
            raise ValueError(f"geomgroup={geomgroup!r}: expected 6 booleans, one per geom group")
        grp = np.clip(_np(model.geom_group).astype(np.int64), 0, 5)
        keep &= gg[grp]
    matid = _np(model.geom_matid).astype(np.int64)
    geom_rgba = jnp.asarray(model.geom_rgba, jnp.float32).reshape(ngeom, 4)
    mat_rgba = jnp.asarray(model.mat_rgba, jnp.float32).reshape(-1, 4)
    # Visibility (ray_eliminate in engine_ray.c) needs concrete colours.
    try:
        alpha = np.where(matid >= 0, np.asarray(mat_rgba)[np.maximum(matid, 0), 3] if mat_rgba.shape[0] else 1.0,
                         np.asarray(geom_rgba)[:, 3])
        keep &= alpha != 0
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        pass  # traced colours: every geom counts as visible
    ids = np.nonzero(keep)[0].astype(np.int32)
    for g in ids:
        t = int(gtype[g])
        if t not in SUPPORTED_TYPES:
            name = ""
            try:
                import mujoco
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g)) or ""
            except Exception:  # mjx.Model has names differently; the id is enough
                name = _geom_name(model, int(g))
            raise ValueError(
                f"geom {int(g)} {name!r} has type {_TYPE_NAMES.get(t, t)}: the depth camera handles only "
                "plane, sphere, capsule, ellipsoid, cylinder, box and mesh geoms; rebuild it from those or "
                "exclude it with geom_mask")
    size = jnp.asarray(model.geom_size, jnp.float32).reshape(ngeom, 3)[ids]
    # Colour: material colour where the geom has a material and the default geom colour (MuJoCo's rule).
    if mat_rgba.shape[0]:
        is_default = jnp.all(geom_rgba == jnp.asarray(_DEFAULT_GEOM_RGBA, jnp.float32), axis=-1)
        use_mat = jnp.asarray(matid >= 0) & is_default
        rgba = jnp.where(use_mat[:, None], mat_rgba[np.maximum(matid, 0)], geom_rgba)
    else:
        rgba = geom_rgba
    types = tuple(int(gtype[g]) for g in ids)
    mesh_local = [i for i, t in enumerate(types) if t == MESH]
    mesh = None
    if mesh_local:
        mesh = meshcast.mesh_table(model, [int(ids[i]) for i in mesh_local], mesh_local)
        if not mesh.geoms:
            mesh = None  # mesh geoms without faces: nothing to hit
    return GeomTable(ids=ids, types=types, size=size, rgba=jnp.clip(rgba[ids], 0.0, 1.0), mesh=mesh)


def _geom_name(model, g: int) -> str:
    try:
        adr = int(_np(model.name_geomadr)[g])
        raw = bytes(_np(model.names))
        return raw[adr:raw.index(b"\0", adr)].decode()
    except Exception:
        return ""


# ----------------------------------------------------------------------------------------------------------
# Per-image, per-geom parameters (small arrays; computed once outside the pixel loop)
# ----------------------------------------------------------------------------------------------------------
def _params(types, size, geom_xpos, geom_xmat, T_world_cam):
    """float32[B, G, 3] p (camera centre in the geom frame), float32[B, G, 3, 3] M (geom-local direction
    of the camera-frame pixel direction r = (x, y, 1): l = M r), bool[B, G] inside."""
    R = T_world_cam[:, :3, :3]
    o = T_world_cam[:, :3, 3]
    Gm = geom_xmat  # [B, G, 3, 3], local -> world
    p = einsum("bgji,bgj->bgi", Gm, o[:, None, :] - geom_xpos)  # full float32: TF32 moves depth by ~0.3 mm
    M = einsum("bgji,bjk->bgik", Gm, R)
    tarr = np.asarray(types)
    s = size[None]
    # inside tests (C returns the exit point from inside a closed surface)
    ins_sphere = jnp.sum(p * p, -1) < s[..., 0] ** 2
    ins_ell = jnp.sum((p / jnp.where(s > 0, s, 1.0)) ** 2, -1) < 1.0
    pz_cl = jnp.clip(p[..., 2], -s[..., 1], s[..., 1])
    ins_caps = p[..., 0] ** 2 + p[..., 1] ** 2 + (p[..., 2] - pz_cl) ** 2 < s[..., 0] ** 2
    ins_box = jnp.all(jnp.abs(p) <= s, -1)
    ins_cyl = p[..., 0] ** 2 + p[..., 1] ** 2 < s[..., 0] ** 2  # inside the INFINITE cylinder (picks the side root)
    inside = jnp.select([jnp.asarray(tarr == SPHERE), jnp.asarray(tarr == ELLIPSOID),
                         jnp.asarray(tarr == CAPSULE), jnp.asarray(tarr == BOX), jnp.asarray(tarr == CYLINDER)],
                        [ins_sphere, ins_ell, ins_caps, ins_box, ins_cyl], False)
    return p, M, inside


# ----------------------------------------------------------------------------------------------------------
# The pixel kernel
# ----------------------------------------------------------------------------------------------------------
def _aff(m, x, y):
    """m: (a, b, c) scalars (broadcast) -> a x + b y + c."""
    return m[0] * x + m[1] * y + m[2]


class _GeomLocal(NamedTuple):
    """One geom's pose and size per image, as the ray tests read them: ``pg[i]`` float32[ipt] its centre in the
    camera frame, ``Mg[i][j]`` float32[ipt] its rotation (geom axes in camera coordinates), ``ing`` bool[ipt]
    the camera inside it, ``sgn_in`` the root choice (near -1 from outside, far +1 from inside), ``sraw[i]``
    float32[ipt] its size, ``sg[i]`` the same broadcast against [ipt, TH, W]."""

    pg: list
    Mg: list
    ing: jax.Array
    sgn_in: jax.Array
    sraw: list
    sg: list


def _bc(v):
    """A scalar per image float32[ipt] -> broadcast against [ipt, TH, W]."""
    return v[..., None, None]


def _hit_plane(G: _GeomLocal, x, y, A):
    """(num, den, hit) of a plane (z = 0 of its frame; ``size[0:2]`` half extents, <= 0 = infinite), hit from above."""
    pg, Mg, ing, sgn_in, sraw, sg = G
    bc = _bc
    lz = _aff([bc(Mg[2][j]) for j in range(3)], x, y)
    pz = bc(pg[2])
    hit = (lz < 0.0) & (pz >= 0.0)
    alz = jnp.abs(lz)
    for a in (0, 1):
        # |p_a + t l_a| <= size_a  with t = -pz / lz  <=>  |p_a lz - pz l_a| <= size_a |lz|
        coef = [bc(pg[a] * Mg[2][j] - pg[2] * Mg[a][j]) for j in range(3)]
        e = _aff(coef, x, y)
        hit = hit & ((sg[a] <= 0.0) | (jnp.abs(e) <= sg[a] * alz))
    return -pz, lz, hit


def _hit_sphere(G: _GeomLocal, x, y, A):
    """(num, den, hit) of a sphere of radius ``size[0]``."""
    pg, Mg, ing, sgn_in, sraw, sg = G
    bc = _bc
    # camera-frame offset w = R^T (o - c) = M^T p (the geom rotation cancels)
    w = [bc(sum(Mg[i][j] * pg[i] for i in range(3))) for j in range(3)]
    b = w[0] * x + w[1] * y + w[2]
    c0 = y * w[2] - w[1]
    c1 = w[0] - x * w[2]
    c2 = x * w[1] - y * w[0]
    disc = A * (sg[0] * sg[0]) - (c0 * c0 + c1 * c1 + c2 * c2)
    num = -b + bc(sgn_in) * jnp.sqrt(jnp.maximum(disc, 0.0))
    return num, A, (disc >= 0.0) & (num >= 0.0)


def _hit_ellipsoid(G: _GeomLocal, x, y, A):
    """(num, den, hit) of an ellipsoid of semi-axes ``size``."""
    pg, Mg, ing, sgn_in, sraw, sg = G
    bc = _bc
    inv = [1.0 / jnp.where(sraw[i] > 0, sraw[i], 1.0) for i in range(3)]
    L = [_aff([bc(Mg[i][j] * inv[i]) for j in range(3)], x, y) for i in range(3)]
    P = [bc(pg[i] * inv[i]) for i in range(3)]
    Ae = L[0] * L[0] + L[1] * L[1] + L[2] * L[2]
    b = L[0] * P[0] + L[1] * P[1] + L[2] * P[2]
    c0 = L[1] * P[2] - L[2] * P[1]
    c1 = L[2] * P[0] - L[0] * P[2]
    c2 = L[0] * P[1] - L[1] * P[0]
    disc = Ae - (c0 * c0 + c1 * c1 + c2 * c2)
    num = -b + bc(sgn_in) * jnp.sqrt(jnp.maximum(disc, 0.0))
    return num, Ae, (disc >= 0.0) & (num >= 0.0)


def _hit_capsule(G: _GeomLocal, x, y, A):
    """(num, den, hit) of a capsule (radius ``size[0]``, half length ``size[1]`` along its z): the round side and the two caps."""
    pg, Mg, ing, sgn_in, sraw, sg = G
    bc = _bc
    r, h = sg[0], sg[1]
    lx = _aff([bc(Mg[0][j]) for j in range(3)], x, y)
    ly = _aff([bc(Mg[1][j]) for j in range(3)], x, y)
    lz = _aff([bc(Mg[2][j]) for j in range(3)], x, y)
    pz = bc(pg[2])
    si = bc(sgn_in)
    # l x p, affine in (x, y)
    cp0 = _aff([bc(pg[2] * Mg[1][j] - pg[1] * Mg[2][j]) for j in range(3)], x, y)
    cp1 = _aff([bc(pg[0] * Mg[2][j] - pg[2] * Mg[0][j]) for j in range(3)], x, y)
    cp2 = _aff([bc(pg[1] * Mg[0][j] - pg[0] * Mg[1][j]) for j in range(3)], x, y)
    lp = _aff([bc(sum(pg[i] * Mg[i][j] for i in range(3))) for j in range(3)], x, y)
    # round side: A' t^2 + 2 b' t + c' = 0 in the xy plane; disc' = A' r^2 - (l x p)_z^2
    As = lx * lx + ly * ly
    bs = lp - lz * pz
    ds = As * (r * r) - cp2 * cp2
    ns = -bs + si * jnp.sqrt(jnp.maximum(ds, 0.0))
    hit_s = (ds >= 0.0) & (ns >= 0.0) & (As > 0.0) & (jnp.abs(pz * As + ns * lz) <= h * As)
    # caps: spheres at (0, 0, +-h); l x (p -+ h e_z) = l x p -+ h (ly, -lx, 0)
    nums = []
    for sgn in (1.0, -1.0):
        e0 = cp0 - (sgn * h) * ly
        e1 = cp1 + (sgn * h) * lx
        dc = A * (r * r) - (e0 * e0 + e1 * e1 + cp2 * cp2)
        nc = -(lp - (sgn * h) * lz) + si * jnp.sqrt(jnp.maximum(dc, 0.0))
        axial = (pz - sgn * h) * A + nc * lz  # (z_hit -+ h) * A
        hemi = axial >= 0.0 if sgn > 0 else axial <= 0.0
        ok = (dc >= 0.0) & (nc >= 0.0) & hemi
        nums.append(jnp.where(ok, nc, jnp.inf))
    nc = jnp.minimum(nums[0], nums[1])
    hit_c = nc < jnp.inf
    # side vs cap: ns / As < nc / A  <=>  ns A < nc As  (both denominators > 0)
    use_s = hit_s & (~hit_c | (ns * A < nc * As))
    num = jnp.where(use_s, ns, nc)
    den = jnp.where(use_s, As, A)
    return num, den, hit_s | hit_c


def _hit_box(G: _GeomLocal, x, y, A):
    """(num, den, hit) of a box of half extents ``size``: the entry face from outside, the exit face from inside."""
    pg, Mg, ing, sgn_in, sraw, sg = G
    bc = _bc
    L = [_aff([bc(Mg[i][j]) for j in range(3)], x, y) for i in range(3)]
    aL = [jnp.abs(v) for v in L]
    # entry faces from outside (side -sign(l_i)), exit faces from inside (side +sign(l_i))
    s_eff = [bc(jnp.where(ing, sraw[i], -sraw[i])) for i in range(3)]
    num = den = None
    hit = None
    for i in range(3):
        j, k = [a for a in range(3) if a != i]
        n_i = jnp.where(L[i] >= 0.0, s_eff[i], -s_eff[i]) - bc(pg[i])
        # hit point on the face plane: p_j + (n_i / l_i) l_j; |.| <= s_j  <=> |p_j l_i + n_i l_j| <= s_j |l_i|
        ej = bc(pg[j]) * L[i] + n_i * L[j]
        ek = bc(pg[k]) * L[i] + n_i * L[k]
        hi = ((n_i * L[i] >= 0.0) & (aL[i] > 0.0) & (jnp.abs(ej) <= sg[j] * aL[i])
              & (jnp.abs(ek) <= sg[k] * aL[i]))
        if num is None:
            num, den, hit = n_i, L[i], hi
        else:
            num = jnp.where(hit, num, n_i)
            den = jnp.where(hit, den, L[i])
            hit = hit | hi
    return num, den, hit


def _hit_cylinder(G: _GeomLocal, x, y, A):
    """(num, den, hit) of a cylinder (radius ``size[0]``, half height ``size[1]`` along its z): the round side
    and the two flat caps, nearest hit from outside, exit point from inside (as C's ``ray_cylinder``).
    ``ing`` is "inside the infinite cylinder" here: it picks the side root (near from outside, far from inside)."""
    pg, Mg, ing, sgn_in, sraw, sg = G
    bc = _bc
    r, h = sg[0], sg[1]
    lx, ly, lz = (_aff([bc(Mg[i][j]) for j in range(3)], x, y) for i in range(3))
    # round side: As t^2 + 2 bs t + (px^2 + py^2 - r^2) = 0; disc = As r^2 - (l x p)_z^2 (no cancellation)
    As = lx * lx + ly * ly
    bs = _aff([bc(pg[0] * Mg[0][j] + pg[1] * Mg[1][j]) for j in range(3)], x, y)
    cz = _aff([bc(pg[1] * Mg[0][j] - pg[0] * Mg[1][j]) for j in range(3)], x, y)
    ds = As * (r * r) - cz * cz
    ns = -bs + bc(sgn_in) * jnp.sqrt(jnp.maximum(ds, 0.0))
    hit_s = (ds >= 0.0) & (ns >= 0.0) & (As > 0.0) & (jnp.abs(bc(pg[2]) * As + ns * lz) <= h * As)
    # one cap can be the nearest hit: the one facing the camera when it is above / below the cylinder's slab,
    # else the one the ray runs towards (an exit); t = nc / lz with nc = z_cap - pz
    pz = pg[2]
    in_slab = jnp.abs(pz) <= sraw[1]
    n_top, n_bot, n_out = bc(sraw[1] - pz), bc(-sraw[1] - pz), bc(jnp.where(pz > 0, sraw[1], -sraw[1]) - pz)
    nc = jnp.where(bc(in_slab), jnp.where(lz >= 0.0, n_top, n_bot), n_out)
    ex = bc(pg[0]) * lz + nc * lx  # (hit x) * lz
    ey = bc(pg[1]) * lz + nc * ly
    alz = jnp.abs(lz)
    hit_c = (nc * lz >= 0.0) & (alz > 0.0) & (ex * ex + ey * ey <= (r * r) * (lz * lz))
    anc = jnp.abs(nc)
    # side vs cap: ns / As < |nc| / |lz|  <=>  ns |lz| < |nc| As
    use_s = hit_s & (~hit_c | (ns * alz < anc * As))
    return jnp.where(use_s, ns, anc), jnp.where(use_s, As, alz), hit_s | hit_c


_HIT = {PLANE: _hit_plane, SPHERE: _hit_sphere, ELLIPSOID: _hit_ellipsoid, CAPSULE: _hit_capsule, BOX: _hit_box,
        CYLINDER: _hit_cylinder}


def _geom_hit(t, g, x, y, A, p, M, inside, size):
    """(num, den, hit) for geom index ``g`` of type ``t`` (one ray test per type, ``_HIT``): depth = num / den
    where hit. x, y: float32[..., TH, W] pixel direction components; A = x^2 + y^2 + 1."""
    if t not in _HIT:
        raise ValueError(f"geom type {t}: unsupported")  # geom_table refuses these earlier
    ing = inside[..., g]
    G = _GeomLocal(pg=[p[..., g, i] for i in range(3)], Mg=[[M[..., g, i, j] for j in range(3)] for i in range(3)],
                   ing=ing, sgn_in=jnp.where(ing, 1.0, -1.0), sraw=[size[..., g, i] for i in range(3)],
                   sg=[_bc(size[..., g, i]) for i in range(3)])
    return _HIT[t](G, x, y, A)


def _id_bits(n: int) -> int:
    return max(1, int(math.ceil(math.log2(max(n, 2)))))


def _pack(num, den, hit, gid, low):
    """Packed hit of one geom: depth bits with the low ``id_bits`` bits replaced by ``gid`` (the geom's table
    index, an int or an int32 broadcast against the tile), ``_MISS`` where it is not hit."""
    bits = lax.bitcast_convert_type(num / den, jnp.int32) & np.int32(0x7FFFFFFF)
    return jnp.where(hit, (bits & ~low) | gid, _MISS)


def _tile_packed(st: _Static, x, y, p, M, inside, size, go):
    """Nearest hit of one tile, packed: int32[ipt, TH, W] = depth bits with the geom index in the low
    ``id_bits`` bits (``_MISS`` where nothing is hit). x: float32[1, 1, W], y: float32[1, TH, 1]; per-image
    params [ipt, G, ...]; ``go``: a traced True.

    Each group of ``GEOMS_PER_KERNEL`` geoms is one fused XLA kernel that is the single consumer of its
    divides and square roots. Groups after the first run inside ``lax.cond(go, ...)``: a conditional is a
    fusion boundary XLA keeps (it strips optimization barriers), and XLA:CPU stops vectorising a single
    fusion of ~40 geoms (10x slower). Mesh geoms are skipped here (``_mesh_pass`` casts them). This is the
    unculled caster (``cull=False``); ``_band_tile`` is the culled one."""
    low = np.int32((1 << _id_bits(len(st.types))) - 1)
    A = x * x + y * y + 1.0
    prim = [g for g, t in enumerate(st.types) if t != MESH]
    if not prim:
        return jnp.full((p.shape[0], y.shape[-2], x.shape[-1]), _MISS, jnp.int32)

    def group(best, gs):
        for g in gs:
            packed = _pack(*_geom_hit(st.types[g], g, x, y, A, p, M, inside, size), np.int32(g), low)
            best = packed if best is None else jnp.minimum(best, packed)
        return best

    best = group(None, prim[:GEOMS_PER_KERNEL])
    for g0 in range(GEOMS_PER_KERNEL, len(prim), GEOMS_PER_KERNEL):
        best = lax.cond(go, partial(group, gs=prim[g0:g0 + GEOMS_PER_KERNEL]), lambda b: b, best)
    return best


# ----------------------------------------------------------------------------------------------------------
# Culling: per band of image rows, the geoms that may be hit there
# ----------------------------------------------------------------------------------------------------------
_CORNERS = np.array([[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0) for sz in (-1.0, 1.0)], np.float32)
CULL_MARGIN_PX = 1.0  # pixels added on every side of a geom's screen rectangle (float32 rounding is far below)
CULL_NEAR = 1e-4  # m: a geom with a box corner closer to the camera plane than this is never culled


def _type_slots(types):
    """Primitive (non-mesh) geoms by type: tuple of (type, table indices of that type), types in table order."""
    out = {}
    for g, t in enumerate(types):
        if t != MESH:
            out.setdefault(t, []).append(g)
    return tuple((t, tuple(gs)) for t, gs in out.items())


def _screen_rects(st: _Static, p, M, size):
    """Conservative pixel rectangle of every geom per image: (umin, umax, vmin, vmax, bounded, behind) each
    [B, G] (p, M, size: [B, G, ...] as in ``_params``).

    The rectangle holds the projection of the geom's bounding box in its own frame (half extents: a sphere's
    (r, r, r), a capsule's (r, r, h + r), a cylinder's (r, r, h), an ellipsoid's and a box's ``size``, a
    finite plane's (size[0], size[1], 0)): with every corner in front of the camera, the projection of the box,
    hence of the geom, lies in the convex hull of the projected corners. ``bounded`` is False (never cull)
    for an infinite plane, and where a corner is within ``CULL_NEAR`` of the camera plane or behind it (then
    the projection is unbounded), or NaN. ``behind``: every corner is behind the camera plane (z < 0; then no
    ray reaches the geom, since a ray's points have z = t >= 0)."""
    tarr = np.asarray(st.types)
    s = size  # [B, G, 3]
    r = s[..., 0:1]
    ext = jnp.where(jnp.asarray(tarr == SPHERE)[None, :, None], jnp.broadcast_to(r, s.shape), s)
    ext = jnp.where(jnp.asarray(tarr == CAPSULE)[None, :, None],
                    jnp.concatenate([r, r, s[..., 1:2] + r], -1), ext)
    ext = jnp.where(jnp.asarray(tarr == CYLINDER)[None, :, None], jnp.concatenate([r, r, s[..., 1:2]], -1), ext)
    ext = jnp.where(jnp.asarray(tarr == PLANE)[None, :, None], s * jnp.asarray([1.0, 1.0, 0.0], s.dtype), ext)
    bounded = ~jnp.asarray(tarr == PLANE)[None] | ((s[..., 0] > 0) & (s[..., 1] > 0))  # [B, G]
    q = jnp.asarray(_CORNERS)[None, None] * ext[:, :, None, :] - p[:, :, None, :]  # [B, G, 8, 3] local corner - p
    cam = einsum("bgji,bgnj->bgni", M, q)  # M^T (q - p): the corner in the camera frame
    z = cam[..., 2]
    front = jnp.all(z > CULL_NEAR, -1)
    zs = jnp.where(z > CULL_NEAR, z, 1.0)
    u = cam[..., 0] / zs * st.fx + st.cx
    v = cam[..., 1] / zs * st.fy + st.cy
    behind = jnp.all(z < 0.0, -1)  # the box lies behind the camera plane: no ray (z = t >= 0) reaches it
    return (jnp.min(u, -1), jnp.max(u, -1), jnp.min(v, -1), jnp.max(v, -1), bounded & front, behind)


def _band_candidates(st: _Static, p, M, size):
    """bool[B, H // band_rows, G]: geom g may be hit by a ray of rows ``[k * band_rows, (k + 1) * band_rows)``
    of image b (conservative: False only where its screen rectangle, ``st.cull_margin`` pixels wider on every
    side, misses those rows or the image's columns, or where it lies behind the camera; an infinite margin
    culls nothing in front of the camera)."""
    umin, umax, vmin, vmax, bounded, behind = _screen_rects(st, p, M, size)
    bh, m = st.band_rows, st.cull_margin
    lo = jnp.arange(st.height // bh, dtype=jnp.float32) * bh - m  # [nb]
    hi = lo + (bh - 1 + 2 * m)
    # written so that a NaN anywhere keeps the geom (every comparison with NaN is False)
    off_img = (umax < -m) | (umin > st.width - 1 + m)
    off = off_img[:, None, :] | (vmax[:, None, :] < lo[None, :, None]) | (vmin[:, None, :] > hi[None, :, None])
    return ~((bounded[:, None, :] & off) | behind[:, None, :])


def _cast_bands(st: _Static, x, P):
    """Culled pass 1: packed nearest primitive hits (as ``_tile_packed``), cast per band of ``st.band_rows``
    image rows over only the geoms that may reach the band. Returns int32[B * H // band_rows, band_rows, W]
    and None (bands in image order), or the bands in pass 1's order and int32[B, H // band_rows] where band k
    of image b is among them.

    Per band and primitive type, the geoms of that type are ordered candidates first (``_band_candidates``)
    and their parameters gathered into the band's slots; a tile casts as many groups of ``cull_group`` slots
    of a type as its band with the most candidates of that type needs (``_band_tile``). A slot past a band's
    candidates holds a geom that cannot be hit there: it is cast all the same (exactly), so every candidate
    is always cast and the result is the one of the same caster culling nothing. Tiles of several bands
    (whole images) take the bands sorted by their number of candidates, so that bands needing few slots share
    tiles (pass 2 gathers them back)."""
    B, G = P.shape[:2]
    H, W, bh, bpt = st.height, st.width, st.band_rows, st.bands_per_tile
    nbi = H // bh
    N = B * nbi
    n_tiles = N // bpt
    if not _type_slots(st.types):  # meshes only: _mesh_pass casts them
        return jnp.full((N, bh, W), _MISS, jnp.int32), None
    p, M, size = P[..., 0:3], P[..., 3:12].reshape(B, G, 3, 3), P[..., 13:16]
    cand = _band_candidates(st, p, M, size)  # [B, nbi, G]
    gidx, cnts = [], []
    for t, gs in _type_slots(st.types):
        c = cand[..., np.asarray(gs)]
        order = jnp.argsort(~c, axis=-1, stable=True)  # candidates first, each in table order
        gidx.append(jnp.asarray(np.asarray(gs, np.int32))[order])
        cnts.append(jnp.sum(c, -1, dtype=jnp.int32))
    gidx = jnp.concatenate(gidx, -1).reshape(N, -1)  # [N, S]: table index of each slot's geom
    cnts = jnp.stack(cnts, -1).reshape(N, -1)  # [N, n_types]
    Pb = P[jnp.arange(B)[:, None, None], gidx.reshape(B, nbi, -1)].reshape(N, -1, P.shape[-1])  # [N, S, 16]
    v0 = jnp.broadcast_to(jnp.arange(nbi, dtype=jnp.float32) * bh, (B, nbi)).reshape(N)
    order = None
    if bpt > 1:
        order = jnp.argsort(jnp.sum(cnts, -1), stable=True)
        Pb, gidx, cnts, v0 = Pb[order], gidx[order], cnts[order], v0[order]

    def tiled(a):
        return a.reshape((n_tiles, bpt) + a.shape[1:])

    tmax = jnp.max(tiled(cnts), axis=1)  # [n_tiles, n_types]: most candidates of each type in a band of the tile
    rows = jnp.arange(bh, dtype=jnp.float32)

    def cast(a):
        v, Pt, gt, tm = a
        y = ((rows[None, :] + v[:, None] - st.cy) * (1.0 / st.fy))[:, :, None]  # [bpt, bh, 1]
        return _band_tile(st, x, y, Pt, gt, tm)

    packed = lax.map(cast, tuple(tiled(a) for a in (v0, Pb, gidx)) + (tmax,)).reshape(N, bh, W)
    if order is None:
        return packed, None
    return packed, jnp.zeros(N, jnp.int32).at[order].set(jnp.arange(N, dtype=jnp.int32)).reshape(B, H // bh)


def _band_tile(st: _Static, x, y, Pt, gt, tm):
    """One tile of the culled pass 1: int32[bpt, bh, W] packed nearest hits. Pt: float32[bpt, S, 16] slot
    parameters (p, M, inside, size), gt: int32[bpt, S] their geoms' table indices, tm: int32[n_types] the most
    candidates of each primitive type in a band of the tile.

    Per type, a ``lax.fori_loop`` of ``ceil(tm / K)`` steps over slot groups of K = ``min(cull_group, n)``
    slots (n: geoms of the type); a step is one fused kernel. The last group starts at ``n - K`` (it may
    cast some geoms of the previous one again: the minimum does not change). With ``st.cull_cond``, a chain
    of ``lax.cond``, one per group, instead (a larger program; on GPUs XLA may run conditionals on the device,
    in CUDA graphs, where a while loop waits for the host at every step)."""
    low = np.int32((1 << _id_bits(len(st.types))) - 1)
    A = x * x + y * y + 1.0
    best = jnp.full((Pt.shape[0], y.shape[-2], x.shape[-1]), _MISS, jnp.int32)
    off = 0
    for ti, (t, gs) in enumerate(_type_slots(st.types)):
        n = len(gs)
        K = min(st.cull_group, n)

        def step(s, best, t=t, n=n, K=K, off=off):
            start = jnp.minimum(s * K, n - K) + off
            P = lax.dynamic_slice_in_dim(Pt, start, K, axis=1)
            g = lax.dynamic_slice_in_dim(gt, start, K, axis=1)
            p, M = P[..., 0:3], P[..., 3:12].reshape(P.shape[:-1] + (3, 3))
            inside, size = P[..., 12] > 0.5, P[..., 13:16]
            for k in range(K):
                hit = _geom_hit(t, k, x, y, A, p, M, inside, size)
                best = jnp.minimum(best, _pack(*hit, g[:, k, None, None], low))
            return best

        if st.cull_cond:  # one conditional per group (traced once each)
            for s0 in range(-(-n // K)):
                best = lax.cond(tm[ti] > s0 * K, partial(step, s0), lambda b: b, best)
        else:
            best = lax.fori_loop(0, (tm[ti] + (K - 1)) // K, step, best)
        off += n
    return best


def _mesh_pass(st: _Static, arrays, p, M, img):
    """Merge the mesh geoms' nearest hits into ``img`` (int32[B, H, W], packed primitive hits, ``_MISS`` where
    none) with ``arj.sim.meshcast``'s rasteriser, ``st.mesh_images`` images per ``lax.map`` step.

    p, M: per-image parameters of every table geom ([B, G, 3], [B, G, 3, 3]). Returns the merged packed image
    int32[B, H, W] and, when ``st.shaded``, the camera-frame (unnormalised) normal float32[B, H, W, 3] of the
    triangle hit at each pixel (0 where the nearest hit is not a triangle), else None."""
    ms = st.mesh
    B, H, W = img.shape
    S, g = st.stamp, st.mesh_images
    gi = np.asarray(ms.geoms)
    cam = (st.fx, st.fy, st.cx, st.cy, W, H)
    low = np.int32((1 << _id_bits(len(st.types))) - 1)
    # shading normal per triangle: outward for a closed mesh (its orientation ``cull``), else towards the camera
    orient = np.concatenate([np.full(tb - ta, c, np.float32) for (ta, tb), c in zip(ms.tri_ranges, ms.cull)])

    def one(a):
        pg, Mg, im = a
        ends, idata, fdata = meshcast.triangle_setup(ms, arrays, pg, Mg, cam, S, st.max_depth)
        buf = jnp.pad(im, ((0, 0), (0, S), (0, S)), constant_values=_MISS)
        buf = meshcast.raster(ends, idata, fdata, arrays.tri_geom, buf, cam, S, st.slots, low, _MISS)
        normal = None
        if st.shaded:
            tri = meshcast.raster_triangle_ids(ends, idata, fdata, arrays.tri_geom, buf, cam, S, st.slots, low,
                                               _MISS)[:, :H, :W]
            b = jnp.arange(tri.shape[0])[:, None, None]
            fd = fdata[b, jnp.maximum(tri, 0)]  # [g, H, W, 13]: ..., camera-frame normal (9:12), numerator (12)
            o = jnp.asarray(orient)[jnp.maximum(tri, 0)]
            # numerator n . (v0 - o) > 0: the normal points away from the camera
            o = jnp.where(o != 0.0, o, jnp.where(fd[..., 12] > 0.0, -1.0, 1.0))
            normal = jnp.where((tri >= 0)[..., None], fd[..., 9:12] * o[..., None], 0.0)
        return buf[:, :H, :W], normal

    def grp(a):
        return a.reshape((B // g, g) + a.shape[1:])

    out, normal = lax.map(one, (grp(p[:, gi]), grp(M[:, gi]), grp(img)))
    return out.reshape(B, H, W), None if normal is None else normal.reshape(B, H, W, 3)


def _decode(st: _Static, best, x, y, p, M, size, rgba, light_cam, mesh_n=None):
    """Packed tile -> (depth, geom_id, gray, rgb|None) for that tile; ``mesh_n``: camera-frame normals of the
    triangles hit (float32[ipt, TH, W, 3], only read where the hit geom is a mesh) or None."""
    k = _id_bits(len(st.types))
    low = np.int32((1 << k) - 1)
    local = best & low
    depth = lax.bitcast_convert_type((best & ~low) | np.int32(1 << (k - 1)), jnp.float32)
    hit = (best != _MISS) & jnp.isfinite(depth) & (depth <= st.max_depth)
    depth = jnp.where(hit, depth, 0.0)
    ids = jnp.asarray(np.asarray(st.ids, np.int32))
    geom_id = jnp.where(hit, ids[local], -1)
    shade = jnp.where(hit, 1.0, 0.0)
    if st.shaded:
        shade = shade * _lambert(st, local, depth, x, y, p, M, size, light_cam, mesh_n)
    luma = rgba[:, 0] * 0.299 + rgba[:, 1] * 0.587 + rgba[:, 2] * 0.114  # [G]
    gray = luma[local] * shade
    rgb = rgba[:, :3][local] * shade[..., None] if st.with_rgb else None
    return depth, geom_id, gray, rgb


def _lambert(st: _Static, local, depth, x, y, p, M, size, light_cam, mesh_n=None):
    """ambient + (1 - ambient) max(0, -n . L) with the outward normal n at the hit (camera frame); a mesh
    triangle's normal is ``(v1 - v0) x (v2 - v0)`` (``mesh_n``)."""
    types = jnp.asarray(np.asarray(st.types, np.int32))[local]
    ipt = p.shape[0]
    bidx = jnp.arange(ipt)[:, None, None]
    pg = p[bidx, local]  # [ipt, TH, W, 3]
    Mg = M[bidx, local]  # [ipt, TH, W, 3, 3]
    sz = size[bidx, local]
    r = jnp.stack(jnp.broadcast_arrays(x, y, jnp.ones_like(x)), -1)
    r = jnp.broadcast_to(r, pg.shape)
    l = einsum("...ij,...j->...i", Mg, r)
    hpt = pg + depth[..., None] * l  # local hit point
    safe = jnp.where(sz > 0, sz, 1.0)
    n_ell = hpt / (safe * safe)
    n_caps = hpt.at[..., 2].set(hpt[..., 2] - jnp.clip(hpt[..., 2], -sz[..., 1], sz[..., 1]))
    rel = jnp.abs(hpt) / safe
    ax = jnp.argmax(rel, -1)
    n_box = jax.nn.one_hot(ax, 3, dtype=hpt.dtype) * jnp.sign(hpt)
    n_plane = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], hpt.dtype), hpt.shape)
    rho = jnp.sqrt(hpt[..., 0] ** 2 + hpt[..., 1] ** 2)
    on_cap = jnp.abs(hpt[..., 2]) * safe[..., 0] >= rho * safe[..., 1]  # |z| / h >= rho / r
    n_cyl = jnp.where(on_cap[..., None], jnp.stack([0.0 * rho, 0.0 * rho, jnp.sign(hpt[..., 2])], -1),
                      hpt.at[..., 2].set(0.0))
    t = types[..., None]
    n = jnp.where(t == PLANE, n_plane, jnp.where(t == BOX, n_box, jnp.where(t == CAPSULE, n_caps, n_ell)))
    n = jnp.where(t == CYLINDER, n_cyl, n)
    n_cam = einsum("...ji,...j->...i", Mg, n)  # M^T n: local -> camera frame
    if mesh_n is not None:
        n_cam = jnp.where(t == MESH, mesh_n, n_cam)
    n_cam = n_cam / jnp.maximum(jnp.linalg.norm(n_cam, axis=-1, keepdims=True), 1e-12)
    lam = jnp.maximum(0.0, -jnp.sum(n_cam * light_cam[:, None, None, :], -1))
    return st.ambient + (1.0 - st.ambient) * lam


@partial(jax.jit, static_argnames=("st",))
def _render(size, rgba, geom_xpos, geom_xmat, T_world_cam, light, mesh_arrays, st: _Static):
    B = T_world_cam.shape[0]
    H, W = st.height, st.width
    ipt, th = st.imgs_per_tile, st.rows_per_tile
    n_rt = H // th
    T = T_world_cam.astype(jnp.float32)
    p, M, inside = _params(st.types, size, geom_xpos.astype(jnp.float32), geom_xmat.astype(jnp.float32), T)
    light_cam = einsum("bji,j->bi", T[:, :3, :3], light)  # R^T L
    x = ((jnp.arange(W, dtype=jnp.float32) - st.cx) * (1.0 / st.fx))[None, None, :]

    # per-tile parameters as lax.map inputs (small: [n_it, ipt, G, ...]); tile i is rows v0.. of images b0..
    def per_tile(a):
        a = a.reshape((B // ipt, ipt) + a.shape[1:])
        return jnp.repeat(a, n_rt, axis=0) if n_rt > 1 else a

    v0 = jnp.tile(jnp.arange(n_rt, dtype=jnp.float32) * th, B // ipt)
    # one parameter array per tile, [n_it, ipt, G, 16] = p (3), M (9), inside (1), size (3): a single
    # operand of the fused kernel whatever the number of geoms
    G = p.shape[1]
    P = jnp.concatenate([p, M.reshape(B, G, 9), inside[..., None].astype(jnp.float32),
                         jnp.broadcast_to(size[None], (B, G, 3))], -1)
    tiles = (v0, per_tile(P), per_tile(light_cam))

    def unpack(Pt):
        return Pt[..., 0:3], Pt[..., 3:12].reshape(Pt.shape[:-1] + (3, 3)), Pt[..., 12] > 0.5, Pt[..., 13:16]
    rows = jnp.arange(th, dtype=jnp.float32)

    def ycoord(v):
        return ((rows + v - st.cy) * (1.0 / st.fy))[None, :, None]

    def cast(a):
        v, Pt, _ = a
        pt, Mt, it, szt = unpack(Pt)
        return _tile_packed(st, x, ycoord(v), pt, Mt, it, szt, v >= 0.0)

    # pass 1: one fused kernel per tile (per slot group when culled) -> packed int32 (the only full-size
    # temporary, 4 B per ray)
    where = None  # culled, bands sorted: per pass-2 tile, where its bands are in pass 1's order
    if st.cull:
        packed, where = _cast_bands(st, x, P)  # [N, bh, W], bands in pass 1's order
        if where is None:  # (reshaped before the barrier: after it, XLA:CPU copies the image)
            packed = packed.reshape((-1, ipt, th, W))
    else:
        packed = lax.map(cast, tiles)
    # a hint to keep pass 2 out of pass 1's fusion; XLA:CPU strips it, which is why render_geoms always
    # makes >= 2 tiles (a one-trip loop is inlined, and then pass 1 no longer fuses)
    packed = lax.optimization_barrier(packed)
    if where is not None and st.mesh is not None:  # the mesh pass takes the image in order
        packed, where = packed[where.reshape(-1)].reshape((-1, ipt, th, W)), None
    mesh_n = None
    if st.mesh is not None:
        # mesh geoms: rasterised triangles min-merged into the packed image (same packing, same geom indices)
        merged, mesh_n = _mesh_pass(st, mesh_arrays, p, M, packed.reshape(B, H, W))
        packed = merged.reshape(packed.shape)
        mesh_n = None if mesh_n is None else mesh_n.reshape(packed.shape + (3,))

    def decode(a):
        (v, Pt, lt), best, mn = a
        if where is not None:  # gather the tile's bands (no second full-size copy of the packed image)
            best = packed[best].reshape((ipt, th, W))
        pt, Mt, _, szt = unpack(Pt)
        return _decode(st, best, x, ycoord(v), pt, Mt, szt, rgba, lt, mn)

    # pass 2: decode depth, geom id and shading tile by tile
    depth, gid, gray, rgb = lax.map(decode, (tiles, packed if where is None else where.reshape(v0.shape[0], -1),
                                             mesh_n))

    def fold(a):  # [n_it, ipt, th, W, ...] -> [B, H, W, ...]
        return a.reshape((B, H, W) + a.shape[4:])

    return DepthRender(fold(depth), fold(gid), fold(gray), None if rgb is None else fold(rgb))


# ----------------------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------------------
def _largest_divisor_at_most(n: int, cap: int) -> int:
    cap = max(1, min(n, cap))
    for d in range(cap, 0, -1):
        if n % d == 0:
            return d
    return 1


def _check_intrinsics(intrinsics):
    """Finite positive focal lengths, a finite principal point, a positive image size (``check_intrinsics``):
    a NaN principal point would otherwise render an all-miss image without a word."""
    check_intrinsics(intrinsics)


def render_geoms(table: GeomTable, geom_xpos, geom_xmat, T_world_cam, intrinsics: Intrinsics, *,
                 max_depth: float = DEFAULT_MAX_DEPTH, chunk: int | None = None, with_rgb: bool = False,
                 light=None, ambient: float = DEFAULT_AMBIENT, stamp: int = MESH_STAMP,
                 slots: int = MESH_SLOTS, cull: bool = True, band_rows: int | None = None,
                 cull_group: int | None = None, cull_cond: bool = False) -> DepthRender:
    """Core caster: B images, image b seeing the geoms of ``table`` posed by ``geom_xpos[b]``/``geom_xmat[b]``.

    Args:
      table: ``geom_table(model, ...)`` (static geometry).
      geom_xpos: float[B, ngeom, 3] world positions (m) of ALL model geoms (``data.geom_xpos``, batched).
      geom_xmat: float[B, ngeom, 3, 3] (or [B, ngeom, 9]) world rotations (local -> world).
      T_world_cam: float[B, 4, 4] camera poses, OpenCV camera frame -> world.
      intrinsics: pinhole ``Intrinsics``; rays pass through pixel centres at integer (u, v), direction
        ``((u - cx) / fx, (v - cy) / fy, 1)`` in the camera frame.
      max_depth: hits farther than this z-depth (m) are "no hit".
      chunk: rays per tile of the ``lax.map`` loop (bounds XLA temporaries); a tile is a block of whole
        rows of one image, or of whole images when ``chunk`` >= H * W. None: ``default_chunk()`` (8192 on
        CPU, 2**22 on GPU).
      with_rgb: also return the colour image.
      light: None (flat shading) or float[3] world direction the light travels, e.g. (0, 0, -1).
      ambient: ambient fraction of the Lambert shading, in [0, 1].
      stamp, slots: mesh rasteriser block edge (pixels) and blocks per image per loop step (``arj.sim.meshcast``;
        speed only, not the result).
      cull, band_rows, cull_group, cull_cond: speed only. ``cull``: cast each band of ``band_rows`` image rows over only
        the primitive geoms whose screen rectangle may reach it (module docstring); the result is the one of
        the same caster culling nothing, bit for bit. False: every geom on every pixel (``_tile_packed``: other
        kernels, whose float32 rounding may move a depth by one packing step, ~1e-6 m). ``band_rows``: None =
        a tile's rows where a tile holds at most ``2 * BAND_ROWS`` rows of one image (CPU), else ``BAND_ROWS``;
        rounded down to a divisor of a tile's rows. ``cull_group``: geoms of one type
        per kernel; None: ``default_cull_group()`` (2 on CPU, 4 on GPU). ``cull_cond``: a ``lax.cond`` per
        group of a type instead of one ``lax.fori_loop`` (``_band_tile``).
    Returns: ``DepthRender`` (see its docstring).
    """
    _check_intrinsics(intrinsics)
    T = jnp.asarray(T_world_cam)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cam.shape={tuple(T.shape)}: expected (B, 4, 4)")
    check_finite("T_world_cam", T, "finite camera-to-world poses (m); a NaN pose would render as all-miss")
    B = int(T.shape[0])
    xpos = jnp.asarray(geom_xpos)
    xmat = jnp.asarray(geom_xmat)
    if xpos.ndim != 3 or xpos.shape[0] != B or xpos.shape[2] != 3:
        raise ValueError(f"geom_xpos.shape={tuple(xpos.shape)}: expected (B={B}, ngeom, 3)")
    ngeom = xpos.shape[1]
    xmat = xmat.reshape(xmat.shape[:2] + (3, 3)) if xmat.ndim == 3 else xmat
    if xmat.shape != (B, ngeom, 3, 3):
        raise ValueError(f"geom_xmat.shape={tuple(jnp.asarray(geom_xmat).shape)}: expected (B={B}, {ngeom}, 3, 3)")
    if not (float(max_depth) > 0):
        raise ValueError(f"max_depth={max_depth!r}: expected a positive distance in meters")
    chunk = default_chunk(chunk)
    if int(chunk) < 1:
        raise ValueError(f"chunk={chunk!r}: expected a positive number of rays per tile")
    if not (0.0 <= float(ambient) <= 1.0):
        raise ValueError(f"ambient={ambient!r}: expected a fraction in [0, 1]")
    cull_group = default_cull_group(cull_group)
    for name, val in (("stamp", stamp), ("slots", slots), ("cull_group", cull_group),
                      ("band_rows", 1 if band_rows is None else band_rows)):
        if int(val) < 1:
            raise ValueError(f"{name}={val!r}: expected a positive integer")
    H, W = int(intrinsics.height), int(intrinsics.width)
    if B == 0:
        z = jnp.zeros((0, H, W), jnp.float32)
        return DepthRender(z, jnp.zeros((0, H, W), jnp.int32), z, jnp.zeros((0, H, W, 3), jnp.float32) if with_rgb else None)
    if len(table.types) == 0:
        z = jnp.zeros((B, H, W), jnp.float32)
        return DepthRender(z, jnp.full((B, H, W), -1, jnp.int32), z, jnp.zeros((B, H, W, 3), jnp.float32) if with_rgb else None)
    chunk = int(chunk)
    # At least two tiles where possible: XLA drops a one-trip loop and then no longer fuses the tile
    # into one kernel (every divide and square root gets materialised, ~50x the temporaries).
    if chunk >= H * W and B > 1:
        ipt, th = _largest_divisor_at_most(B, min(chunk // (H * W), B // 2)), H
    else:
        ipt, th = 1, _largest_divisor_at_most(H, max(1, min(chunk // W, H // 2 if B == 1 else H)))
    shaded = light is not None
    if shaded:
        try:
            lv = np.asarray(light, np.float64)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            lv = None  # traced light direction: checked by the caller
        if lv is not None and (lv.shape != (3,) or not np.all(np.isfinite(lv)) or np.linalg.norm(lv) == 0):
            raise ValueError(f"light={light!r}: expected a finite non-zero world direction float[3] or None")
        light = jnp.asarray(light, jnp.float32)
        light = light / jnp.linalg.norm(light)
    else:
        light = jnp.zeros(3, jnp.float32)
    st = _Static(types=tuple(table.types), ids=tuple(int(i) for i in table.ids), fx=float(intrinsics.fx),
                 fy=float(intrinsics.fy), cx=float(intrinsics.cx), cy=float(intrinsics.cy), width=W, height=H,
                 imgs_per_tile=ipt, rows_per_tile=th, max_depth=float(max_depth), with_rgb=bool(with_rgb),
                 shaded=shaded, ambient=float(ambient))
    if cull:
        # a tile of at most 2 * BAND_ROWS rows of one image (CPU) is one band: pass 1 then keeps the tiles
        # of pass 2 (another tiling costs XLA:CPU a copy of the packed image, 4 bytes per ray)
        one = band_rows is None and th < H and th <= 2 * BAND_ROWS
        bh = th if one else _largest_divisor_at_most(th, band_rows or BAND_ROWS)  # pass 2 tiles hold whole bands
        n_bands = B * (H // bh)
        # as many bands per tile as a tile's rays, at least two tiles (see above)
        bpt = _largest_divisor_at_most(n_bands, min(max(1, ipt * th * W // (bh * W)), max(1, n_bands // 2)))
        st = st._replace(cull=True, band_rows=bh, bands_per_tile=bpt, cull_group=int(cull_group),
                         cull_margin=float(CULL_MARGIN_PX), cull_cond=bool(cull_cond))
    mesh = getattr(table, "mesh", None)
    arrays = None
    if mesh is not None:
        # images rasterised together: as many as ``chunk`` rays hold (one on CPU), a divisor of B
        st = st._replace(mesh=mesh._replace(arrays=None), stamp=int(stamp), slots=int(slots),
                         mesh_images=_largest_divisor_at_most(B, max(1, chunk // (H * W))))
        arrays = meshcast.MeshArrays(*(jnp.asarray(a) for a in mesh.arrays))
    ids = np.asarray(table.ids)
    args = commit_to_one_device((jnp.asarray(table.size, jnp.float32), jnp.asarray(table.rgba, jnp.float32),
                                 xpos[:, ids], xmat[:, ids], T, light, arrays))
    return _render(*args, st)


def render_depth(model, data, T_world_cam, intrinsics: Intrinsics, *, max_depth: float = DEFAULT_MAX_DEPTH,
                 geom_mask=None, geomgroup=None, chunk: int | None = None, with_rgb: bool = False,
                 light=None, ambient: float = DEFAULT_AMBIENT, cull: bool = True, band_rows: int | None = None,
                 cull_group: int | None = None, cull_cond: bool = False) -> DepthRender:
    """Render ONE scene (``data`` unbatched: ``geom_xpos[ngeom, 3]``, ``geom_xmat[ngeom, 3, 3]``) from B
    camera poses ``T_world_cam: float[B, 4, 4]`` (camera -> world, OpenCV camera frame).

    ``model``: ``mjx.Model`` or ``mujoco.MjModel``; ``data``: ``mjx.Data`` or ``mujoco.MjData`` after forward
    kinematics. ``geom_mask``: bool[ngeom] of geoms that may be hit (None = all visible geoms);
    ``geomgroup``: 6 bools as in ``mj_ray`` (None = all groups). Other arguments as ``render_geoms``.
    Returns ``DepthRender`` with arrays [B, H, W] (see its docstring). Depth is z-depth in meters, 0 = no hit.
    """
    T = jnp.asarray(T_world_cam)
    if T.ndim == 2:
        raise ValueError(f"T_world_cam.shape={tuple(T.shape)}: expected (B, 4, 4); add a leading batch axis")
    _check_intrinsics(intrinsics)
    table = geom_table(model, geom_mask, geomgroup)
    xpos = jnp.asarray(data.geom_xpos)
    xmat = jnp.asarray(data.geom_xmat)
    if xpos.ndim != 2:
        raise ValueError(f"data.geom_xpos.shape={tuple(xpos.shape)}: expected (ngeom, 3) (one scene); "
                         "use render_depth_scenes for batched data")
    B = T.shape[0] if T.ndim == 3 else 0
    xmat = xmat.reshape(-1, 3, 3)
    xpos_b = jnp.broadcast_to(xpos[None], (B,) + xpos.shape)
    xmat_b = jnp.broadcast_to(xmat[None], (B,) + xmat.shape)
    return render_geoms(table, xpos_b, xmat_b, T, intrinsics, max_depth=max_depth, chunk=chunk,
                        with_rgb=with_rgb, light=light, ambient=ambient, cull=cull, band_rows=band_rows,
                        cull_group=cull_group, cull_cond=cull_cond)


def render_depth_scenes(model, data, T_world_cam, intrinsics: Intrinsics, *, max_depth: float = DEFAULT_MAX_DEPTH,
                        geom_mask=None, geomgroup=None, chunk: int | None = None, with_rgb: bool = False,
                        light=None, ambient: float = DEFAULT_AMBIENT, cull: bool = True,
                        band_rows: int | None = None, cull_group: int | None = None,
                        cull_cond: bool = False) -> DepthRender:
    """Render B scenes, one camera each: ``data.geom_xpos: float[B, ngeom, 3]``, ``data.geom_xmat:
    float[B, ngeom, 3, 3]`` (a vmapped ``mjx.Data``), ``T_world_cam: float[B, 4, 4]``. The model (geom types,
    sizes, colours) is shared. Other arguments and the result as ``render_depth``."""
    _check_intrinsics(intrinsics)
    table = geom_table(model, geom_mask, geomgroup)
    xpos = jnp.asarray(data.geom_xpos)
    xmat = jnp.asarray(data.geom_xmat)
    if xpos.ndim != 3:
        raise ValueError(f"data.geom_xpos.shape={tuple(xpos.shape)}: expected (B, ngeom, 3) (batched scenes)")
    xmat = xmat.reshape(xpos.shape[:2] + (3, 3))
    return render_geoms(table, xpos, xmat, T_world_cam, intrinsics, max_depth=max_depth, chunk=chunk,
                        with_rgb=with_rgb, light=light, ambient=ambient, cull=cull, band_rows=band_rows,
                        cull_group=cull_group, cull_cond=cull_cond)
