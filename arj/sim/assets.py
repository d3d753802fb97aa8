"""Layer 2: the bundled object set -- real object models by name, ``gr:<name>`` and ``arj:mug``.

``gr:<name>`` objects are built from the kitchen models of the ``gymnasium-robotics`` package (Farama
Foundation, MIT; the kitchen models ``Copyright 2020 Google LLC``, Apache-2.0), an optional extra::

    pip install -e '.[objects]'

The package is never imported: its files are read. Each object is one body of a kitchen model file
(``kitchen_franka/kitchen_assets/item_assets/<part>_chain.xml``) with its child bodies at their rest pose
(doors closed), its visual geoms only (the ``*_collision`` classes are left out): STL meshes from
``kitchen_assets/meshes`` and the model's boxes, capsules, cylinders and spheres, turned into triangles, each
placed by the model's body and geom frames. The parts become ONE triangle mesh (each part cleaned alone: parts
that touch are not welded) which goes through the mesh-object pipeline of ``arj.sim.mesh_objects`` like a file
(z up, scaled, footprint centre at the origin, the checks), so every option of a mesh name applies:
``"gr:kettle?size=0.15&kind=free"``. Without ``size`` / ``scale`` the object gets its ``BundledObject.size``
(the kitchen models are furniture-sized; the table-top studies need objects of 0.1-0.25 m).

``arj:mug`` is arj's own mesh mug (``mug_mesh``: a revolved cup and a swept handle, 864 triangles, generated
here, no package needed) for the mug lift of Table 5.2: the visual mesh is what the camera sees; its collision
geometry is primitives fitted to it, invisible to the camera (alpha 0): the support box under its base and the
three handle capsules the fingers grasp, the same as the built-in ``mug``'s, so MJX collides it (box-capsule,
plane-box) and the mug task's expert, frames and success check apply (``task_of``).

Which objects are rotationally symmetric seen from above (``BundledObject.symmetric``): align-and-repeat refuses
those (the alignment's confidence collapses), it does not guess their yaw (docs/objects.md).
"""
from __future__ import annotations

import dataclasses
import functools
import importlib.util
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

__all__ = ["AssetError", "GR_PREFIX", "ARJ_PREFIX", "PACKAGE", "INSTALL_HINT", "BundledObject", "BUNDLED",
           "BUNDLED_NAMES", "is_bundled_path", "bundled", "bundled_parts", "kitchen_dir", "mug_mesh", "task_of",
           "MUG_NAME", "add_mug_collision", "mug_frames_params"]

GR_PREFIX = "gr:"
ARJ_PREFIX = "arj:"
PACKAGE = "gymnasium_robotics"
INSTALL_HINT = "pip install -e '.[objects]' (or: pip install 'gymnasium-robotics>=1.4.2')"
MUG_NAME = "arj:mug"
_KITCHEN = ("envs", "assets", "kitchen_franka", "kitchen_assets")


@dataclasses.dataclass(frozen=True)
class BundledObject:
    """One bundled object. name: its object name (``gr:<key>`` / ``arj:mug``); chain: the kitchen model file
    (``item_assets/<chain>``); body: the body in it whose subtree is the object; meshes: instead of a body, only
    the geoms of these mesh names (anywhere in the chain); local: place the parts in ``body``'s own frame (not
    the chain's root frame); size: m, default longest footprint side; symmetric: rotationally symmetric seen
    from above (refused by align-and-repeat); rgba: its colour; what: one line for the docs; task: the task
    object it stands in for (``"mug"``) or None."""

    name: str
    size: float
    symmetric: bool
    rgba: tuple
    what: str
    chain: str = ""
    body: str = ""
    meshes: tuple = ()
    local: bool = False
    task: str | None = None


_WHITE, _STEEL, _BLUE, _BLACK = (0.9, 0.9, 0.88, 1.0), (0.7, 0.72, 0.75, 1.0), (0.35, 0.45, 0.7, 1.0), \
    (0.2, 0.2, 0.22, 1.0)
BUNDLED = {b.name: b for b in (
    BundledObject("gr:kettle", 0.20, False, _WHITE, "kettle: body mesh, spout, arched handle (capsules)",
                  "kettle_chain.xml", "kettleroot"),
    BundledObject("gr:microwave", 0.20, False, _BLACK, "microwave: body, door, window, button, feet meshes, "
                  "bar handle", "microwave_chain.xml", "microroot"),
    BundledObject("gr:hinge_cabinet", 0.22, False, _BLUE, "wall cabinet with two hinged doors and their bar "
                  "handles (boxes, cylinders)", "hingecabinet_chain.xml", "hingecab"),
    BundledObject("gr:slide_cabinet", 0.22, False, _BLUE, "wall cabinet with a sliding door and its bar handle",
                  "slidecabinet_chain.xml", "slide"),
    BundledObject("gr:oven_knob", 0.10, False, _STEEL, "stove knob: disc, grip bar and the marker nub",
                  "oven_chain.xml", "knob 1", local=True),
    BundledObject("gr:light_switch", 0.10, False, _STEEL, "light switch: base plate mesh and lever",
                  "oven_chain.xml", "lightswitchbaseroot", local=True),
    BundledObject("gr:cabinet_drawer", 0.20, False, _BLUE, "open drawer box with its front panel (mesh)",
                  "counters_chain.xml", meshes=("cabinetdrawer",)),
    BundledObject("gr:oven_handle", 0.20, False, _STEEL, "oven door bar handle, curved (mesh; 11 mm tall)",
                  "oven_chain.xml", meshes=("ovenhandle",)),
    BundledObject("gr:hood", 0.22, True, _STEEL, "range hood mesh: seen from above a flat rectangle, 2-fold "
                  "symmetric (refused)", "oven_chain.xml", meshes=("hood",)),
    BundledObject("gr:burner", 0.16, True, _BLACK, "burner plate mesh (round: refused by the alignment)",
                  "oven_chain.xml", meshes=("burnerplate",)),
    BundledObject("gr:stove_rim", 0.16, True, _STEEL, "burner rim ring mesh (round: refused)", "oven_chain.xml",
                  meshes=("stoverim",)),
    BundledObject(MUG_NAME, 0.112, False, (0.85, 0.82, 0.75, 1.0), "arj's mesh mug (generated, MIT like arj): "
                  "the built-in mug's shape as one mesh, graspable", task="mug"),
)}
BUNDLED_NAMES = tuple(BUNDLED)


def is_bundled_path(path: str) -> bool:
    """True when ``path`` (an object name's part before any ``?``) is in the bundled namespace (``gr:`` or
    ``arj:``), known or not (``bundled`` says which are known)."""
    return isinstance(path, str) and path.strip().startswith((GR_PREFIX, ARJ_PREFIX))


class AssetError(ValueError):
    """A bundled object is unknown or its asset package is missing or broken (``arj.sim.mesh_objects`` raises it
    on as its ``MeshFileError``); the message names the object and, where it helps, the install command."""


def _error(msg: str):
    return AssetError(msg)


def bundled(path: str) -> BundledObject:
    """The ``BundledObject`` of name ``path``; ``AssetError`` (a ValueError) naming it and the known names."""
    b = BUNDLED.get(path.strip())
    if b is None:
        raise _error(f"bundled object {path!r}: unknown; expected one of {list(BUNDLED_NAMES)} (docs/objects.md)")
    return b


def task_of(path: str) -> str | None:
    """The task object a bundled name stands in for (``arj:mug`` -> ``"mug"``), else None."""
    b = BUNDLED.get(path.strip()) if is_bundled_path(path) else None
    return None if b is None else b.task


def kitchen_dir(name: str = "") -> Path:
    """The ``kitchen_assets`` folder of the installed ``gymnasium-robotics`` (found without importing it).
    ``AssetError`` naming ``name`` and the install command when the package is not installed or lacks
    the folder (``AssetError``)."""
    try:
        spec = importlib.util.find_spec(PACKAGE)
    except (ImportError, ValueError):
        spec = None
    roots = list(spec.submodule_search_locations or []) if spec is not None else []
    for root in roots:
        d = Path(root).joinpath(*_KITCHEN)
        if (d / "item_assets").is_dir() and (d / "meshes").is_dir():
            return d
    who = f"bundled object {name!r}" if name else "the bundled gr: objects"
    if not roots:
        raise _error(f"{who} needs the asset package gymnasium-robotics, which is not installed: {INSTALL_HINT}")
    raise _error(f"{who}: the installed gymnasium-robotics has no kitchen models under "
                 f"{'/'.join(_KITCHEN)}: {INSTALL_HINT}")


# ----------------------------------------------------------------------------------------------------------
# kitchen model files -> triangle parts
# ----------------------------------------------------------------------------------------------------------
def _vec(el, key, n, default):
    text = el.get(key)
    if text is None:
        return np.array(default, np.float64)
    v = np.array([float(t) for t in text.split()], np.float64)
    return v[:n] if v.shape[0] >= n else np.concatenate([v, np.zeros(n - v.shape[0])])


def _rot(el) -> np.ndarray:
    """3x3 rotation of an MJCF element's quat (w x y z) or euler (radians, intrinsic xyz: MuJoCo's default)."""
    if el.get("quat") is not None:
        w, x, y, z = _vec(el, "quat", 4, (1, 0, 0, 0)) / np.linalg.norm(_vec(el, "quat", 4, (1, 0, 0, 0)))
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    R = np.eye(3)
    for axis, a in zip("xyz", _vec(el, "euler", 3, (0, 0, 0))):
        c, s = math.cos(a), math.sin(a)
        Ra = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]], "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
              "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]
        R = R @ np.array(Ra)
    return R


def _frame(el) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rot(el)
    T[:3, 3] = _vec(el, "pos", 3, (0, 0, 0))
    return T


def _primitive(kind: str, size: np.ndarray):
    import trimesh

    if kind == "box":
        m = trimesh.creation.box(extents=2.0 * size[:3])
    elif kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif kind == "capsule":
        m = trimesh.creation.capsule(height=2.0 * size[1], radius=size[0], count=[24, 12])
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=size[0], height=2.0 * size[1], sections=32)
    else:
        return None
    V = np.asarray(m.vertices, np.float64)
    V = V - (V.max(0) + V.min(0)) / 2.0  # centred on the geom frame, as MuJoCo's primitives
    return V, np.asarray(m.faces, np.int64)


def _mesh_files(d: Path, chain: str) -> dict:
    asset = d / "item_assets" / chain.replace("_chain.xml", "_asset.xml")
    out = {}
    for m in ET.parse(asset).getroot().iter("mesh"):
        if m.get("name") and m.get("file"):
            out[m.get("name")] = (d / "meshes" / Path(m.get("file")).name, _vec(m, "scale", 3, (1, 1, 1)))
    return out


def _read_stl(path: Path, scale):
    import trimesh

    tm = trimesh.load(str(path), file_type="stl", force="mesh", process=False)
    return np.asarray(tm.vertices, np.float64) * scale, np.asarray(tm.faces, np.int64)


def _walk(el, T, files, only_meshes, out):
    for child in el:
        if child.tag == "geom":
            cls = child.get("class") or ""
            if cls.endswith("_collision") or int(child.get("group", "1")) >= 3:
                continue
            mesh = child.get("mesh")
            if only_meshes and mesh not in only_meshes:
                continue
            kind = child.get("type") or ("mesh" if mesh else "sphere")
            if kind == "mesh":
                if mesh not in files:
                    continue
                path, scale = files[mesh]
                V, F = _read_stl(path, scale)
            else:
                prim = _primitive(kind, _vec(child, "size", 3, (0, 0, 0)))
                if prim is None:
                    continue
                V, F = prim
            Tg = T @ _frame(child)
            out.append((V @ Tg[:3, :3].T + Tg[:3, 3], F))
        elif child.tag == "body":
            _walk(child, T @ _frame(child), files, only_meshes, out)


def _find_body(root, name):
    for b in root.iter("body"):
        if b.get("name") == name:
            return b
    return None


@functools.lru_cache(maxsize=32)
def _kitchen_parts(name: str, d: str) -> tuple:
    b = BUNDLED[name]
    dp = Path(d)
    chain = dp / "item_assets" / b.chain
    try:
        root = ET.parse(chain).getroot()
        files = _mesh_files(dp, b.chain)
        out = []
        if b.meshes:
            # the first geom of each named mesh (the burner plate is used four times), in its own frame
            for mesh in b.meshes:
                if mesh not in files:
                    raise _error(f"bundled object {name!r}: mesh {mesh!r} is not in {chain}")
                out.append(_read_stl(*files[mesh]))
        else:
            body = _find_body(root, b.body)
            if body is None:
                raise _error(f"bundled object {name!r}: body {b.body!r} is not in {chain}")
            _walk(body, np.eye(4) if b.local else _frame(body), files, (), out)
    except (OSError, ET.ParseError, ValueError) as e:
        if isinstance(e, AssetError):
            raise
        raise _error(f"bundled object {name!r}: the model file {chain} of gymnasium-robotics could not be read "
                     f"({type(e).__name__}: {str(e)[:200]}): reinstall it ({INSTALL_HINT})") from None
    if not out:
        raise _error(f"bundled object {name!r}: no visual geoms found in {chain}")
    return tuple(out)


def bundled_parts(path: str) -> tuple:
    """The triangle parts of bundled object ``path``: a tuple of (float64[V, 3] vertices in the model's units
    (m), int64[F, 3] faces), z up, not yet scaled or centred. ``AssetError`` for an unknown name or a
    missing asset package (naming the install command)."""
    b = bundled(path)
    if b.name == MUG_NAME:
        return mug_mesh()
    return _kitchen_parts(b.name, str(kitchen_dir(b.name)))


# ----------------------------------------------------------------------------------------------------------
# arj's mesh mug
# ----------------------------------------------------------------------------------------------------------
MUG_SECTIONS = 48
HANDLE_TUBE_SIDES = 12


def _revolve(profile: np.ndarray, sections: int):
    """Closed surface of revolution of float[P, 2] (r, z) points about z, first and last on the axis (r = 0):
    vertices float64[V, 3], faces int64[F, 3] (outward for a profile running counter-clockwise in (r, z))."""
    a = 2.0 * np.pi * np.arange(sections) / sections
    ring = profile[1:-1]  # off-axis points
    V = [np.array([[0.0, 0.0, profile[0, 1]]]), np.array([[0.0, 0.0, profile[-1, 1]]])]
    pts = (ring[:, None, 0:1] * np.stack([np.cos(a), np.sin(a)], -1)[None]).reshape(-1, 2)
    V.append(np.concatenate([pts, np.repeat(ring[:, 1], sections)[:, None]], 1))
    V = np.concatenate(V, 0)
    idx = lambda i, k: 2 + i * sections + (k % sections)  # noqa: E731
    F = []
    n = ring.shape[0]
    for k in range(sections):
        F.append((0, idx(0, k + 1), idx(0, k)))
        F.append((1, idx(n - 1, k), idx(n - 1, k + 1)))
        for i in range(n - 1):
            F.append((idx(i, k), idx(i, k + 1), idx(i + 1, k + 1)))
            F.append((idx(i, k), idx(i + 1, k + 1), idx(i + 1, k)))
    return V, np.asarray(F, np.int64)


def _tube(path: np.ndarray, radius: float, sides: int):
    """Closed tube of ``radius`` along float[P, 3] ``path`` in the x-z plane, flat caps at both ends."""
    a = 2.0 * np.pi * np.arange(sides) / sides
    V, F = [], []
    for p in range(path.shape[0]):
        t = path[min(p + 1, len(path) - 1)] - path[max(p - 1, 0)]
        t = t / np.linalg.norm(t)
        b = np.array([0.0, 1.0, 0.0])  # the path lies in the x-z plane
        nrm = np.cross(b, t)
        V.append(path[p] + radius * (np.cos(a)[:, None] * nrm + np.sin(a)[:, None] * b))
    V = np.concatenate(V + [path[:1], path[-1:]], 0)
    P = path.shape[0]
    c0, c1 = P * sides, P * sides + 1
    for p in range(P - 1):
        for k in range(sides):
            i, j = p * sides + k, p * sides + (k + 1) % sides
            F += [(i, j, j + sides), (i, j + sides, i + sides)]
    for k in range(sides):
        F.append((c0, (k + 1) % sides, k))
        F.append((c1, (P - 1) * sides + k, (P - 1) * sides + (k + 1) % sides))
    return V, np.asarray(F, np.int64)


@functools.lru_cache(maxsize=1)
def mug_mesh() -> tuple:
    """arj's mesh mug, in metres, z up, the built-in ``mug``'s dimensions (``arj.sim.objects``: radius 4 cm,
    height 9 cm, 6 mm wall, 8 mm bottom; the handle a 6 mm tube whose vertical bar is at x = 6.6 cm between
    z = 2.2 and 7.2 cm, joined to the wall by rounded bends): two closed parts, a revolved cup and a swept handle.
    Returns ((vertices float64[V, 3], faces int64[F, 3]), ...)."""
    from arj.sim import objects as o

    R, H, w, bottom = o.MUG_RADIUS, o.MUG_HEIGHT, o.MUG_WALL, 0.008
    # the cup: outer wall up, rim, inner wall down, inner bottom (counter-clockwise in (r, z))
    profile = np.array([(0.0, 0.0), (R - 0.002, 0.0), (R, 0.002), (R, H), (R - w, H), (R - w, bottom),
                        (0.0, bottom)])
    cup = _revolve(profile, MUG_SECTIONS)
    x0, x1 = R - 0.003, o.MUG_HANDLE_X          # from inside the wall to the bar's axis
    z0, z1 = o.MUG_HANDLE_Z
    rb = 0.008                                  # bend radius of the two outer corners
    pts = [(x0, z1), (x1 - rb, z1)]
    pts += [(x1 - rb + rb * math.sin(t), z1 - rb + rb * math.cos(t)) for t in np.linspace(0, np.pi / 2, 7)[1:]]
    pts += [(x1, z0 + rb)]
    pts += [(x1 - rb + rb * math.cos(t), z0 + rb - rb * math.sin(t)) for t in np.linspace(0, np.pi / 2, 7)[1:]]
    pts += [(x0, z0)]
    path = np.array([(x, 0.0, z) for x, z in pts])
    handle = _tube(path, o.MUG_HANDLE_R, HANDLE_TUBE_SIDES)
    return (cup, handle)


def add_mug_collision(spec, body, prefix: str, shift=(0.0, 0.0)) -> None:
    """The collision primitives of ``arj:mug`` on ``body``: the built-in mug's support square under the base
    and its three handle capsules, invisible (alpha 0: the camera sees only the mesh), with the built-in mug's
    masses, contact bits and friction; ``shift`` (m, m): the cup axis in the object frame (the object frame's
    origin is the footprint centre, which the handle moves off the axis)."""
    from arj.sim import objects as o

    sx, sy = (float(v) for v in shift)

    clear = (0.5, 0.5, 0.5, 0.0)
    mat = o.add_material(spec, clear)
    common = dict(rgba=list(clear), material=mat, group=o.GROUP_OBJECT)
    body.add_geom(name=f"{prefix}_support", type=o._BOX, size=[0.024, 0.024, 0.004], pos=[sx, sy, 0.004],
                  mass=0.1, contype=o.BIT_SUPPORT, conaffinity=o.BIT_TABLE, friction=[1.0, 0.005, 0.0001],
                  **common)
    z0, z1 = o.MUG_HANDLE_Z
    grip = dict(contype=o.BIT_GRASP, conaffinity=0, friction=[1.5, 0.03, 0.001], condim=4, solref=[0.01, 1.0])
    r = o.MUG_HANDLE_R
    body.add_geom(name=f"{prefix}_handle", type=o._CAPSULE, size=[r, 0, 0],
                  fromto=[sx + o.MUG_HANDLE_X, sy, z0, sx + o.MUG_HANDLE_X, sy, z1], mass=0.01, **grip, **common)
    for k, z in enumerate((z0, z1)):
        body.add_geom(name=f"{prefix}_handle_bar{k}", type=o._CAPSULE, size=[r, 0, 0],
                      fromto=[sx + o.MUG_RADIUS - 0.002, sy, z, sx + o.MUG_HANDLE_X, sy, z], mass=0.004, **grip,
                      **common)


def mug_frames_params(height: float, shift=(0.0, 0.0)) -> tuple:
    """(frames, params) of ``arj:mug``: the built-in mug's (reach, grasp, handle; lift_height, handle_*), its
    cup axis at ``shift`` (m, m) in the object frame."""
    from arj.sim import objects as o

    sx, sy = (float(v) for v in shift)
    z0, z1 = o.MUG_HANDLE_Z
    zc = 0.5 * (z0 + z1)
    frames = (("reach", (sx, sy - 0.02, height + 0.06, 0.3)),
              ("grasp", (sx + o.MUG_HANDLE_X, sy, zc, math.pi / 2.0)),
              ("handle", (sx + o.MUG_HANDLE_X, sy, zc, math.pi / 2.0)))
    params = (("lift_height", 0.05), ("handle_radius", o.MUG_HANDLE_R), ("handle_z_min", z0),
              ("handle_z_max", z1))
    return frames, params
