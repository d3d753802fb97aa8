"""Layer 2: table-top objects from triangle-mesh files (OBJ, STL, PLY), loaded with ``trimesh``.

A mesh object is named by its file path, optionally followed by options in URL-query form::

    "models/drill.obj"                         # file units are metres, z up
    "models/drill.stl?size=0.18"               # scaled so the longest footprint side is 0.18 m
    "scan.ply?scale=0.001&up=y&kind=free"      # millimetre file, y up, free-jointed (rests on the table)
    "mug.obj?size=0.12&reach=0.01,0,0.16,0.5&rgba=0.8,0.2,0.2,1"

A bundled object (``arj.sim.assets``: ``"gr:kettle"``, ``"gr:microwave?size=0.15"``, ``"arj:mug"``) is a mesh
object too: its path is its name, its triangles come from the asset package instead of a file, and every option
applies (``arj:mug``: only ``reach`` and ``rgba``).

The name is the whole object description, so it travels through the studies as an object name does
(``make_scene(name)``, ``sample_live_poses(key, n, name)``, ``ReachConfig.objects``) and ``ObjectInfo.name`` is
that string. Options (docs/objects.md):

* ``size`` (m): longest side of the footprint rectangle after scaling; ``scale``: factor on the file's units
  (at most one of the two; neither: scale 1, the file is in metres).
* ``up``: ``z`` (default) or ``y`` (the file's +y is turned to +z, as many OBJ exporters write).
* ``kind``: ``mocap`` (default; the pose is imposed, like the built-in reach objects) or ``free`` (free joint;
  the convex hull collides with the table plane, so the object rests on it under physics).
* ``reach``: ``x,y,z,yaw`` (m, m, m, rad) the reach frame in the object frame; default the top centre: above
  the footprint centre, ``REACH_CLEARANCE`` above the top, finger axis along the footprint's long side.
* ``rgba``: the colour (default: the file's mean face / vertex / material colour, else grey).
* ``mass`` (kg, ``kind=free`` only; default ``FREE_MASS``).

Object frame (as every object, ``arj.sim.objects``): the mesh is turned z up, scaled, and moved so that its
lowest point lies on the table (z = 0) and the centre of its footprint rectangle (the axis-aligned bounding
rectangle of its top-down projection, in the file's own x / y) is the origin. Its yaw is the file's.

Geoms (every one with a material): the mesh itself as a visual geom (``GROUP_OBJECT``, seen by the depth
camera and ``mj_ray``, never collided) and, for ``kind=free``, the mesh's convex hull (``scipy.spatial``;
at most ``HULL_MAX_VERTICES`` vertices) as an invisible support geom (alpha 0: rays skip it) colliding with the
table plane only -- MJX collides plane-mesh pairs (``plane_convex`` on the hull's vertices), so the object
rests on its true lowest points (a box would put any object on a flat slab). Why not more: docs/objects.md.

Bad input raises ``MeshFileError`` (a ``ValueError``) naming the file and the problem: a missing or empty
file, one trimesh cannot read, no triangles, more than ``MAX_TRIANGLES`` triangles (counted from the header
or the face lines before the mesh is loaded), non-finite vertices, a non-manifold edge (shared by more than
two triangles), a flat or degenerate shape, a size out of range or a footprint that does not fit the
workspace (``check_fits``).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
import zlib
from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np

from arj.sim import assets
from arj.sim.objects import (BIT_SUPPORT, BIT_TABLE, GROUP_OBJECT, ObjectInfo, add_material)

__all__ = ["MESH_SUFFIXES", "MAX_TRIANGLES", "MAX_HEIGHT", "MIN_SIZE", "REACH_CLEARANCE", "HULL_MAX_VERTICES",
           "FREE_MASS", "MeshFileError", "MeshOptions", "MeshModel", "is_mesh_name", "parse_mesh_name",
           "mesh_name", "load_mesh", "mesh_object_info", "add_mesh_object", "check_fits", "count_triangles",
           "object_label"]

MESH_SUFFIXES = (".obj", ".stl", ".ply")
MAX_TRIANGLES = 2_000_000   # more is refused before the mesh is loaded (issue 19)
MAX_HEIGHT = 0.35           # m: taller objects would reach the start pose's camera (TCP 0.5 m above the table)
MIN_SIZE = 0.01             # m: a footprint whose longest side is below this is not an object for 2-4 mm cells
REACH_CLEARANCE = 0.06      # m: default reach TCP above the object's top (finger tips 3.5 cm above it)
HULL_MAX_VERTICES = 32      # vertices of the support hull (MuJoCo's maxhullvert; MJX's plane_convex is O(vertices))
FREE_MASS = 0.3             # kg: default mass of a free mesh object (on its hull; the visual mesh is massless)
DEFAULT_RGBA = (0.62, 0.6, 0.57, 1.0)

_UP = ("z", "y")
_KINDS = ("mocap", "free")
_OPTION_KEYS = ("size", "scale", "up", "kind", "reach", "rgba", "mass")


class MeshFileError(ValueError):
    """A mesh object's file or options are unusable; the message names the file and the problem."""


def _asset(fn, *args):
    """``fn(*args)`` of ``arj.sim.assets``, its ``AssetError`` raised as a ``MeshFileError`` (same message)."""
    try:
        return fn(*args)
    except assets.AssetError as e:
        raise MeshFileError(str(e)) from None


@dataclasses.dataclass(frozen=True)
class MeshOptions:
    """A parsed mesh object name (hashable). path: the file as written in the name; size (m) / scale: see the
    module docstring (None: not given); up: "z" or "y"; kind: "mocap" or "free"; reach: (x, y, z, yaw) or None
    (the default top-centre frame); rgba: 4 floats or None (from the file); mass: kg or None."""

    path: str
    size: float | None = None
    scale: float | None = None
    up: str = "z"
    kind: str = "mocap"
    reach: tuple | None = None
    rgba: tuple | None = None
    mass: float | None = None


class MeshModel(NamedTuple):
    """A loaded, checked mesh in the object frame (read-only numpy arrays).

    vertices: float64[V, 3] (m); faces: int32[F, 3] vertex indices; hull_vertices: float64[Vh, 3] and
    hull_faces: int32[Fh, 3]: its convex hull (m); half_extents: (hx, hy) m of the footprint rectangle;
    radius: m, largest distance of a vertex from the z axis; height: m, top above the table; scale: the factor
    applied to the file's units; rgba: the colour; source_triangles: triangles in the file; closed: every
    edge shared by exactly two triangles; origin: (x, y) m, where the source's own frame origin lies in the object
    frame (after scaling; the bundled ``arj:mug`` places its collision primitives by it).
    """

    vertices: np.ndarray
    faces: np.ndarray
    hull_vertices: np.ndarray
    hull_faces: np.ndarray
    half_extents: tuple
    radius: float
    height: float
    scale: float
    rgba: tuple
    source_triangles: int
    closed: bool
    origin: tuple = (0.0, 0.0)


# ----------------------------------------------------------------------------------------------------------
# names
# ----------------------------------------------------------------------------------------------------------
def _split(name: str):
    path, _, query = name.partition("?")
    return path, query


def is_mesh_name(name) -> bool:
    """True when ``name`` is a string whose path part (before any ``?``) ends in .obj, .stl or .ply (any case),
    or names a bundled object (``gr:<name>``, ``arj:mug``: ``arj.sim.assets``; known or not -- an unknown one is
    refused by ``parse_mesh_name``). Says nothing about whether the file exists (``load_mesh`` does)."""
    if not isinstance(name, str):
        return False
    path, _ = _split(name)
    if assets.is_bundled_path(path):
        return True
    return path.strip().lower().endswith(MESH_SUFFIXES) and len(path.strip()) > 4


def _floats(text: str, n: int, key: str, name: str) -> tuple:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise MeshFileError(f"mesh object {name!r}: option {key}={text!r}: expected {n} finite comma-separated "
                            "numbers")
    return vals


def parse_mesh_name(name: str) -> MeshOptions:
    """``MeshOptions`` of a mesh object name (see the module docstring); ``MeshFileError`` for a name that is
    not a mesh path or an unknown / malformed option. Does not touch the file."""
    if not is_mesh_name(name):
        raise MeshFileError(f"object name {name!r}: expected a mesh file path ending in one of {MESH_SUFFIXES}")
    path, query = _split(name)
    path = path.strip()
    bundled = _asset(assets.bundled, path) if assets.is_bundled_path(path) else None  # unknown names raise here
    opts = {}
    for item in filter(None, query.split("&")):
        key, eq, val = item.partition("=")
        key, val = key.strip(), val.strip()
        if key not in _OPTION_KEYS or not eq:
            raise MeshFileError(f"mesh object {name!r}: option {item!r}: expected key=value with key one of "
                                f"{_OPTION_KEYS}")
        if key in opts:
            raise MeshFileError(f"mesh object {name!r}: option {key!r} given twice")
        if key in ("size", "scale", "mass"):
            (v,) = _floats(val, 1, key, name)
            if not v > 0:
                raise MeshFileError(f"mesh object {name!r}: option {key}={val}: expected a positive number")
            opts[key] = v
        elif key == "up":
            if val not in _UP:
                raise MeshFileError(f"mesh object {name!r}: option up={val!r}: expected one of {_UP}")
            opts[key] = val
        elif key == "kind":
            if val not in _KINDS:
                raise MeshFileError(f"mesh object {name!r}: option kind={val!r}: expected one of {_KINDS}")
            opts[key] = val
        elif key == "reach":
            opts[key] = _floats(val, 4, key, name)
        else:
            rgba = _floats(val, 4, key, name)
            if not all(0.0 <= c <= 1.0 for c in rgba) or rgba[3] == 0.0:
                raise MeshFileError(f"mesh object {name!r}: option rgba={val!r}: expected 4 numbers in [0, 1], "
                                    "alpha > 0 (an invisible object cannot be seen by the camera)")
            opts[key] = rgba
    if "size" in opts and "scale" in opts:
        raise MeshFileError(f"mesh object {name!r}: give size (longest footprint side, m) or scale, not both")
    if bundled is not None and bundled.name == assets.MUG_NAME:
        bad = sorted(set(opts) - {"reach", "rgba", "kind"})
        if bad or opts.get("kind", "free") != "free":
            raise MeshFileError(f"mesh object {name!r}: arj:mug is free-jointed at its built size (its collision "
                                f"primitives are fitted to the mesh); options {bad or ['kind=mocap']} are not "
                                "allowed (reach and rgba are)")
        opts["kind"] = "free"
    if "mass" in opts and opts.get("kind", "mocap") != "free":
        raise MeshFileError(f"mesh object {name!r}: option mass needs kind=free (a mocap object has no dynamics)")
    return MeshOptions(path=path, **opts)


def mesh_name(path, *, size=None, scale=None, up="z", kind="mocap", reach=None, rgba=None, mass=None) -> str:
    """The object name of mesh file ``path`` with these options (the inverse of ``parse_mesh_name``; defaults
    are left out). ``MeshFileError`` for bad options."""
    parts = []
    for key, val, default in (("size", size, None), ("scale", scale, None), ("up", up, "z"),
                              ("kind", kind, "mocap"), ("mass", mass, None)):
        if val != default:
            parts.append(f"{key}={val!r}" if isinstance(val, float) else f"{key}={val}")
    for key, val in (("reach", reach), ("rgba", rgba)):
        if val is not None:
            parts.append(f"{key}=" + ",".join(repr(float(v)) for v in val))
    name = str(path) + ("?" + "&".join(parts) if parts else "")
    parse_mesh_name(name)
    return name


def object_label(name: str) -> str:
    """A file-name-safe label of an object name, for per-object outputs (``demo_<label>.npz``): a built-in
    name unchanged; a mesh name as ``<file stem>-<crc32 of the whole name, 8 hex digits>`` (two meshes of the
    same stem, or one file with two sizes, get different labels)."""
    if not is_mesh_name(name):
        return str(name)
    stem = Path(_split(name)[0].strip()).stem
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).strip("._") or "mesh"
    return f"{stem}-{zlib.crc32(name.encode()) & 0xFFFFFFFF:08x}"


# ----------------------------------------------------------------------------------------------------------
# loading and checks
# ----------------------------------------------------------------------------------------------------------
def _err(path, problem: str) -> MeshFileError:
    return MeshFileError(f"mesh file {str(path)!r}: {problem}")


def count_triangles(path) -> int:
    """Triangles in mesh file ``path`` without loading it: the binary STL header's count, ASCII STL facets,
    the PLY header's face count (polygons), or OBJ face lines (an n-gon counts n - 2). -1 when the count cannot
    be told cheaply (the loaded mesh is counted then)."""
    p = Path(path)
    suffix = p.suffix.lower()
    size = p.stat().st_size
    with open(p, "rb") as f:
        if suffix == ".stl":
            head = f.read(84)
            if len(head) == 84:
                n = int(np.frombuffer(head[80:84], "<u4")[0])
                if 84 + 50 * n == size:
                    return n
            f.seek(0)
            return _count_token(f, b"endfacet")
        if suffix == ".ply":
            if f.read(3) != b"ply":
                return -1
            f.seek(0)
            for _ in range(10000):
                line = f.readline(4096)
                if not line:
                    break
                words = line.split()
                if words[:2] == [b"element", b"face"] and len(words) == 3 and words[2].isdigit():
                    return int(words[2])
                if words[:1] == [b"end_header"]:
                    return 0
            return -1
        n = 0
        for line in f:
            if line.startswith(b"f ") or line.startswith(b"f\t"):
                n += max(len(line.split()) - 3, 0)
        return n


def _count_token(f, token: bytes) -> int:
    n, tail = 0, b""
    while True:
        block = f.read(1 << 22)
        if not block:
            return n
        buf = tail + block
        n += buf.count(token)
        tail = buf[-(len(token) - 1):]  # shorter than the token: holds none, so nothing is counted twice


def _rgba_of(tm) -> tuple:
    vis = getattr(tm, "visual", None)
    try:
        kind = vis.kind
        if kind in ("face", "vertex"):
            c = np.asarray(vis.face_colors if kind == "face" else vis.vertex_colors, np.float64)
            if c.ndim == 2 and c.shape[1] == 4 and c.shape[0]:
                rgba = c.mean(0) / 255.0
                return tuple(float(v) for v in np.clip(rgba[:3], 0, 1)) + (1.0,)
        mat = getattr(vis, "material", None)
        main = getattr(mat, "main_color", None)
        if main is not None:
            c = np.asarray(main, np.float64) / 255.0
            return tuple(float(v) for v in np.clip(c[:3], 0, 1)) + (1.0,)
    except Exception:  # any visual trimesh cannot summarise: the default colour
        pass
    return DEFAULT_RGBA


def _read(path: Path, shown: str):
    """Vertices float64[V, 3], faces int64[F, 3] and the colour of file ``path`` (after the cheap checks)."""
    import trimesh

    if not path.exists():
        raise _err(shown, f"does not exist (looked for {path.resolve()})")
    if not path.is_file():
        raise _err(shown, "is not a file")
    if path.stat().st_size == 0:
        raise _err(shown, "is empty (0 bytes)")
    try:
        n = count_triangles(path)
    except OSError as e:
        raise _err(shown, f"cannot be read ({e})") from None
    if n > MAX_TRIANGLES:
        raise _err(shown, f"has {n:,} triangles, more than the {MAX_TRIANGLES:,} arj accepts: decimate it first "
                          "(e.g. with trimesh's simplify_quadric_decimation or MeshLab)")
    try:
        tm = trimesh.load(str(path), file_type=path.suffix.lower().lstrip("."), force="mesh", process=False)
    except Exception as e:
        raise _err(shown, f"could not be read as {path.suffix.upper().lstrip('.')} by trimesh "
                          f"({type(e).__name__}: {str(e)[:200]})") from None
    V = np.asarray(getattr(tm, "vertices", np.zeros((0, 3))), np.float64).reshape(-1, 3)
    F = np.asarray(getattr(tm, "faces", np.zeros((0, 3))), np.int64).reshape(-1, 3)
    if F.shape[0] == 0:
        raise _err(shown, "has no triangles (an empty mesh, or only points)")
    if F.shape[0] > MAX_TRIANGLES:
        raise _err(shown, f"has {F.shape[0]:,} triangles, more than the {MAX_TRIANGLES:,} arj accepts: decimate "
                          "it first")
    if F.min() < 0 or F.max() >= V.shape[0]:
        raise _err(shown, f"a face names vertex {int(F.max())}, but the file has {V.shape[0]} vertices")
    if not np.all(np.isfinite(V)):
        bad = int(np.sum(~np.all(np.isfinite(V), 1)))
        raise _err(shown, f"has {bad} vertices with non-finite (NaN / inf) coordinates")
    return V, F, _rgba_of(tm)


def _clean(V, F, shown: str):
    """Merge coincident vertices, drop degenerate triangles and unused vertices; refuse non-manifold edges.
    Returns (V, F, closed)."""
    span = float(np.ptp(V, 0).max())
    if not span > 0:
        raise _err(shown, "all vertices coincide (a degenerate mesh)")
    # one int64 key per vertex: 21 bits per axis, i.e. coordinates within span / 2**21 (~5e-7 of the mesh's
    # extent) merge -- the copies of a vertex in an STL file, or float noise of an exporter
    q = np.round((V - V.min(0)) * ((2 ** 21 - 1) / span)).astype(np.int64)
    key = (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    V = V[first]
    F = inv.reshape(-1)[F]
    a, b, c = F[:, 0], F[:, 1], F[:, 2]
    area2 = np.linalg.norm(np.cross(V[b] - V[a], V[c] - V[a]), axis=1)
    keep = (a != b) & (b != c) & (a != c) & (area2 > 0)
    F = F[keep]
    if F.shape[0] == 0:
        raise _err(shown, "has only degenerate (zero-area) triangles")
    used = np.unique(F)
    remap = np.full(V.shape[0], -1, np.int64)
    remap[used] = np.arange(used.shape[0])
    V, F = V[used], remap[F]
    e = np.sort(np.stack([F, np.roll(F, -1, 1)], -1).reshape(-1, 2), 1)
    key, count = np.unique(e[:, 0] * V.shape[0] + e[:, 1], return_counts=True)
    over = count > 2
    if over.any():
        k = int(key[np.argmax(over)])
        p0, p1 = V[k // V.shape[0]], V[k % V.shape[0]]
        raise _err(shown, f"is not manifold: {int(over.sum())} edges are shared by more than two triangles (e.g. "
                          f"{int(count[np.argmax(over)])} triangles share the edge from "
                          f"({p0[0]:.4g}, {p0[1]:.4g}, {p0[2]:.4g}) to ({p1[0]:.4g}, {p1[1]:.4g}, {p1[2]:.4g}) in "
                          "file units): repair it (e.g. trimesh or MeshLab) before using it as an object")
    return V, F.astype(np.int32), bool(np.all(count == 2))


HULL_DIRECTIONS = 256  # above HULL_CANDIDATES vertices, the hull is taken over the extreme vertices along
HULL_CANDIDATES = 20000  # this many directions plus the lowest layer's outline (qhull is slow on big meshes)


def _hull_candidates(V):
    """Indices of vertices that bound float64[V, 3] well: the extreme vertex along each of ``HULL_DIRECTIONS``
    near-uniform directions (a support error of about 1 % of the extent at worst) and the outline of the
    vertices within 1e-4 of the extent of the lowest point, so the support polygon on the table is exact."""
    from scipy.spatial import ConvexHull, QhullError

    k = np.arange(HULL_DIRECTIONS) + 0.5
    z = 1.0 - 2.0 * k / HULL_DIRECTIONS
    phi = np.pi * (1.0 + 5 ** 0.5) * k
    r = np.sqrt(1.0 - z * z)
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    c = (V - V.mean(0)).astype(np.float32)
    dirs = dirs.astype(np.float32)
    idx = np.unique(np.concatenate([np.argmax(c @ dirs[i:i + 32].T, axis=0)  # 32 directions at a time: the
                                    for i in range(0, HULL_DIRECTIONS, 32)]))  # products stay small
    bottom = np.nonzero(V[:, 2] <= V[:, 2].min() + 1e-4 * float(np.ptp(V, 0).max()))[0]
    if bottom.shape[0] >= 3:
        try:
            bottom = bottom[ConvexHull(V[bottom, :2]).vertices]
        except (QhullError, ValueError):
            pass
    return np.union1d(idx, bottom)


def _hull(V):
    """Convex hull of float64[V, 3] points: vertices float64[H, 3] and outward faces int32[Fh, 3]; both empty
    when the points span no volume (all in one plane). Above ``HULL_CANDIDATES`` points, the hull of
    ``_hull_candidates``."""
    from scipy.spatial import ConvexHull, QhullError

    if V.shape[0] > HULL_CANDIDATES:
        V = V[_hull_candidates(V)]
    try:
        h = ConvexHull(V)
    except (QhullError, ValueError):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
    if not h.volume > 1e-12 * float(np.ptp(V, 0).max()) ** 3:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
    idx = np.asarray(h.vertices)
    remap = np.full(V.shape[0], -1, np.int64)
    remap[idx] = np.arange(idx.shape[0])
    hv, hf = V[idx], remap[np.asarray(h.simplices)]
    n = np.cross(hv[hf[:, 1]] - hv[hf[:, 0]], hv[hf[:, 2]] - hv[hf[:, 0]])
    flip = np.einsum("ij,ij->i", n, hv[hf[:, 0]] - hv.mean(0)) < 0
    hf[flip] = hf[flip][:, ::-1]
    return hv, hf.astype(np.int32)


def _bundled_source(opts: MeshOptions):
    """Vertices, faces, colour, source triangles and closedness of a bundled object: its parts, each cleaned
    alone and then concatenated (parts that touch are not welded into non-manifold edges)."""
    b = _asset(assets.bundled, opts.path)
    parts = _asset(assets.bundled_parts, opts.path)
    Vs, Fs, closed, n_src, off = [], [], True, 0, 0
    for V, F in parts:
        n_src += int(F.shape[0])
        V, F, c = _clean(np.asarray(V, np.float64), np.asarray(F, np.int64), f"{opts.path} (a part)")
        Vs.append(V)
        Fs.append(F.astype(np.int64) + off)
        off += V.shape[0]
        closed = closed and c
    return np.concatenate(Vs, 0), np.concatenate(Fs, 0).astype(np.int32), b.rgba, n_src, closed


@functools.lru_cache(maxsize=32)
def _load_cached(opts: MeshOptions, resolved: str, stamp: tuple) -> MeshModel:
    shown = opts.path
    if assets.is_bundled_path(opts.path):
        V, F, rgba_file, n_src, closed = _bundled_source(opts)
        if opts.size is None and opts.scale is None and opts.path != assets.MUG_NAME:
            opts = dataclasses.replace(opts, size=_asset(assets.bundled, opts.path).size)
    else:
        V, F, rgba_file = _read(Path(resolved), shown)
        n_src = int(F.shape[0])
        V, F, closed = _clean(V, F, shown)
    if opts.up == "y":  # the file's +y becomes +z (rotation by +90 deg about x): (x, y, z) -> (x, -z, y)
        V = np.stack([V[:, 0], -V[:, 2], V[:, 1]], 1)
    lo, hi = V.min(0), V.max(0)
    side = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    if not side > 0 or not hi[2] - lo[2] > 0:
        what = "flat (no height)" if side > 0 else "a vertical sheet or line (no footprint)"
        raise _err(shown, f"is {what} with z up{' after up=y' if opts.up == 'y' else ''}: not a table-top object")
    scale = opts.size / side if opts.size is not None else (opts.scale if opts.scale is not None else 1.0)
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    V = (V - centre) * scale
    # what MuJoCo will store (float32) decides the extents the scene relies on
    V32 = V.astype(np.float32).astype(np.float64)
    hx, hy = (float(v) for v in np.abs(V32[:, :2]).max(0))
    height = float(V32[:, 2].max())
    if 2 * max(hx, hy) < MIN_SIZE:
        raise _err(shown, f"footprint {2 * hx:.4g} x {2 * hy:.4g} m (scale {scale:.4g}) is smaller than "
                          f"{MIN_SIZE} m: give the object's size (?size=<longest footprint side in m>)")
    if height > MAX_HEIGHT:
        raise _err(shown, f"is {height:.4g} m tall (scale {scale:.4g}), taller than {MAX_HEIGHT} m (the gripper "
                          "starts 0.5 m above the table): give a smaller size or scale (?size=... or ?scale=...; "
                          "a file in mm needs ?scale=0.001), or up=y for a y-up file")
    if opts.kind == "free" and opts.path != assets.MUG_NAME:  # arj:mug stands on its support box
        hv, hf = _hull(V)
    else:  # a mocap object has no support geom
        hv, hf = np.zeros((0, 3)), np.zeros((0, 3), np.int32)
    ro = lambda a: (a.setflags(write=False), a)[1]  # noqa: E731
    return MeshModel(vertices=ro(V), faces=ro(F), hull_vertices=ro(hv), hull_faces=ro(hf), half_extents=(hx, hy),
                     radius=float(np.hypot(V32[:, 0], V32[:, 1]).max()), height=height, scale=float(scale),
                     rgba=opts.rgba or rgba_file, source_triangles=n_src, closed=closed,
                     origin=(float(-centre[0] * scale), float(-centre[1] * scale)))


def load_mesh(name: str | MeshOptions) -> MeshModel:
    """Load and check the mesh of object ``name`` (a mesh object name or its ``MeshOptions``); see the module
    docstring for the frame and the checks. Cached per (options, resolved path, file modification time and
    size): a changed file is read again. ``MeshFileError`` names the file and the problem."""
    opts = name if isinstance(name, MeshOptions) else parse_mesh_name(name)
    if assets.is_bundled_path(opts.path):  # the asset package's folder: a reinstall is a new version
        b = _asset(assets.bundled, opts.path)
        where = "" if b.name == assets.MUG_NAME else str(_asset(assets.kitchen_dir, b.name))
        return _load_cached(opts, where, ("bundled",))
    p = Path(os.path.expanduser(opts.path))
    try:
        st = p.stat()
        stamp = (st.st_mtime_ns, st.st_size)
    except OSError:
        stamp = None
    if stamp is None:
        _read(p, opts.path)  # raises the missing-file error
    return _load_cached(opts, str(p.resolve()), stamp)


def _reach_frame(opts: MeshOptions, mm: MeshModel) -> tuple:
    if opts.reach is not None:
        return tuple(float(v) for v in opts.reach)
    hx, hy = mm.half_extents
    return (0.0, 0.0, mm.height + REACH_CLEARANCE, 0.0 if hx >= hy else math.pi / 2.0)


def _info(name: str, opts: MeshOptions, mm: MeshModel, prefix: str) -> ObjectInfo:
    hx, hy = mm.half_extents
    free = opts.kind == "free"
    if opts.path == assets.MUG_NAME:  # the built-in mug's frames and task parameters, at the cup axis
        frames, task_params = assets.mug_frames_params(mm.height, mm.origin)
        if opts.reach is not None:
            frames = (("reach", tuple(float(v) for v in opts.reach)),) + frames[1:]
        params = (("rest_z", 0.0), ("scale", mm.scale), ("triangles", float(mm.faces.shape[0]))) + task_params
        return ObjectInfo(name=name, root_body=prefix, kind="free", half_extents=(hx + 1e-4, hy + 1e-4),
                          radius=mm.radius + 1e-4, height=mm.height, joints=(f"{prefix}_free",), frames=frames,
                          params=params, geom_prefix=prefix)
    if free and mm.hull_faces.shape[0] == 0:
        raise _err(opts.path, "spans no volume (all its points lie in one plane): kind=free needs a solid to rest "
                              "on the table; use the default kind=mocap")
    params = (("rest_z", 0.0), ("scale", mm.scale), ("triangles", float(mm.faces.shape[0])),
              ("mass", float(opts.mass or FREE_MASS) if free else 0.0))
    return ObjectInfo(name=name, root_body=prefix, kind=opts.kind, half_extents=(hx + 1e-4, hy + 1e-4),
                      radius=mm.radius + 1e-4, height=mm.height, joints=(f"{prefix}_free",) if free else (),
                      frames=(("reach", _reach_frame(opts, mm)),), params=params, geom_prefix=prefix)


def mesh_object_info(name: str, prefix: str = "obj") -> ObjectInfo:
    """``ObjectInfo`` of mesh object ``name`` (loads and checks the file; no MjSpec)."""
    opts = parse_mesh_name(name)
    return _info(name, opts, load_mesh(opts), prefix)


def add_mesh_object(spec: mujoco.MjSpec, name: str, prefix: str = "obj") -> ObjectInfo:
    """Add mesh object ``name`` to ``spec`` under the world body at the origin with yaw 0: a body ``prefix``
    (mocap, or with free joint ``<prefix>_free``), the visual mesh geom ``<prefix>_mesh`` (asset
    ``<prefix>_mesh``) and, for ``kind=free``, the invisible support hull ``<prefix>_hull``. Returns its
    ``ObjectInfo``; ``MeshFileError`` for a bad file or name."""
    opts = parse_mesh_name(name)
    mm = load_mesh(opts)
    info = _info(name, opts, mm, prefix)
    free = opts.kind == "free"
    vis = spec.add_mesh(name=f"{prefix}_mesh", uservert=mm.vertices.ravel().tolist(),
                        userface=mm.faces.ravel().tolist())
    vis.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # any surface, closed or not, is valid
    if free:
        body = spec.worldbody.add_body(name=prefix)
        body.add_freejoint(name=f"{prefix}_free")
    else:
        body = spec.worldbody.add_body(name=prefix, mocap=True)
    rgba = list(mm.rgba)
    body.add_geom(name=f"{prefix}_mesh", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{prefix}_mesh", rgba=rgba,
                  material=add_material(spec, rgba), group=GROUP_OBJECT, contype=0, conaffinity=0, density=0.0)
    if opts.path == assets.MUG_NAME:
        assets.add_mug_collision(spec, body, prefix, mm.origin)
    elif free:
        hull = spec.add_mesh(name=f"{prefix}_hull", uservert=mm.hull_vertices.ravel().tolist(),
                             userface=mm.hull_faces.ravel().tolist())
        hull.maxhullvert = HULL_MAX_VERTICES
        hull.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
        clear = (0.5, 0.5, 0.5, 0.0)
        body.add_geom(name=f"{prefix}_hull", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{prefix}_hull",
                      rgba=list(clear), material=add_material(spec, clear), group=GROUP_OBJECT,
                      contype=BIT_SUPPORT, conaffinity=BIT_TABLE, mass=info.param("mass"),
                      friction=[1.0, 0.005, 0.0001])
    return info


def check_fits(info: ObjectInfo, workspace: float, need: float, yaws_text: str) -> None:
    """Raise ``MeshFileError`` (naming the file) when mesh object ``info``'s footprint, which needs a
    ``need`` m square at the yaws used (``yaws_text``), does not fit the ``workspace`` m square."""
    opts = parse_mesh_name(info.name)
    hx, hy = info.half_extents
    raise _err(opts.path, f"its footprint ({2 * hx:.3f} x {2 * hy:.3f} m, scale {info.param('scale'):.4g}) needs "
                          f"a {need:.3f} m square {yaws_text} and does not fit the {workspace} m workspace: give a "
                          "smaller size (?size=<longest footprint side in m>) or scale (a file in mm: ?scale=0.001)")
