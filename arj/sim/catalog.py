"""Layer 2: object names -> objects: a built-in object (``arj.sim.objects``) or a mesh file
(``arj.sim.mesh_objects``), in one place, so neither of those two modules imports the other's dispatch."""
from __future__ import annotations

import mujoco

from arj.sim import assets, mesh_objects
from arj.sim.objects import _BUILDERS, EXTRA_OBJECTS, OBJECT_NAMES, TASK_OBJECTS, ObjectInfo

__all__ = ["is_object_name", "check_name", "add_object", "object_info", "object_label", "task_of"]


def task_of(name) -> str | None:
    """The task object of Table 5.2 that object ``name`` is (``"button"``, ``"mug"``, ``"drawer"``), or None: a
    built-in task object is itself; the bundled mesh mug ``arj:mug`` (``arj.sim.assets``) is a ``"mug"``, with
    the built-in mug's frames, grasp geoms and success check."""
    if not isinstance(name, str):
        return None
    if name in TASK_OBJECTS:
        return name
    path = name.partition("?")[0]
    return assets.task_of(path) if assets.is_bundled_path(path) else None


def is_object_name(name, allowed=None) -> bool:
    """True when ``name`` names an object: one of ``allowed`` (default every built-in object,
    ``OBJECT_NAMES + EXTRA_OBJECTS``) or a mesh file path (``arj.sim.mesh_objects.is_mesh_name``; whether
    the file is usable is checked when it is loaded)."""
    allowed = OBJECT_NAMES + EXTRA_OBJECTS if allowed is None else tuple(allowed)
    return isinstance(name, str) and (name in allowed or mesh_objects.is_mesh_name(name))


def check_name(name):
    """ValueError unless ``name`` is a built-in object or a well-formed mesh file name (the file is read later)."""
    if isinstance(name, str) and name in _BUILDERS:
        return
    if mesh_objects.is_mesh_name(name):
        mesh_objects.parse_mesh_name(name)  # malformed options raise here; the file is read by object_info
        return
    raise ValueError(f"object_name={name!r}: expected one of {OBJECT_NAMES + EXTRA_OBJECTS}, a bundled object "
                     f"({', '.join(assets.BUNDLED_NAMES)}) or a mesh file path ending in {mesh_objects.MESH_SUFFIXES}")


def add_object(spec: mujoco.MjSpec, name: str, prefix: str = "obj") -> ObjectInfo:
    """Add object ``name`` (one of ``OBJECT_NAMES`` / ``EXTRA_OBJECTS``, or a mesh file path, see
    ``arj.sim.mesh_objects``) to ``spec`` under the world body, at the origin with yaw 0 (its per-scene pose
    is set later in ``mjx.Data``). Body, joint and geom names start with ``prefix``. Returns its
    ``ObjectInfo``; ValueError for an unknown name (``MeshFileError``, a ValueError, for a bad mesh file)."""
    check_name(name)
    if name in _BUILDERS:
        return _BUILDERS[name](spec, prefix)
    return mesh_objects.add_mesh_object(spec, name, prefix)


def object_info(name: str) -> ObjectInfo:
    """``ObjectInfo`` of object ``name`` without building a scene (a built-in object is built into a scratch
    MjSpec; a mesh file is loaded and checked, cached per file version)."""
    check_name(name)
    if name in _BUILDERS:
        return add_object(mujoco.MjSpec(), name)
    return mesh_objects.mesh_object_info(name)


def object_label(name: str) -> str:
    """File-name-safe label of an object name for per-object outputs (``demo_<label>.npz``): a built-in name
    itself, a mesh path ``<stem>-<crc32 of the name>`` (``arj.sim.mesh_objects.object_label``)."""
    return mesh_objects.object_label(name)
