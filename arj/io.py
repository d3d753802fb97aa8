"""Layer 0: atomic, validated, pickle-free files (recordings, checkpoints, results).

* ``atomic_write_bytes`` / ``atomic_write_text`` / ``atomic_write_json``: write to a temporary file in the
  target folder, fsync, then ``os.replace``; a crash leaves either the old file or the new one.
* ``save_arrays`` / ``load_arrays``: one ``.npz`` of named arrays plus a JSON header holding a format name,
  a version, the user's metadata and a SHA-256 of every array, checked on load (``allow_pickle=False``).
* ``save_pytree`` / ``load_pytree``: a pytree of arrays (nested dicts / lists / tuples / NamedTuples
  flattened to named leaves) through ``save_arrays``; loading checks the structure against a template.
"""
from __future__ import annotations

import hashlib
import io as _io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "save_arrays", "load_arrays",
           "save_pytree", "load_pytree", "FileFormatError", "append_jsonl", "read_jsonl"]

_HEADER_KEY = "__arj_header__"


class FileFormatError(ValueError):
    """A file is corrupted, truncated, of another format or version, or does not match what was expected."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """``atomic_write_bytes`` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "__array__"):
        return np.asarray(o).tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int = 2) -> Path:
    """Atomically write ``obj`` as JSON (NumPy/JAX scalars and arrays become numbers and lists)."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, default=_json_default, allow_nan=True) + "\n")


def append_jsonl(path: str | os.PathLike, record: dict) -> None:
    """Append one JSON line and fsync: a killed process loses at most the line being written, and
    ``read_jsonl`` skips a torn last line."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(record, default=_json_default) + "\n"
    with open(path, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """All complete records of a JSON-lines file ([] if it does not exist); a torn final line is ignored."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if k == len(lines) - 1:
                break  # torn last line of a killed writer
            raise FileFormatError(f"{path}: line {k + 1} is not valid JSON")
    return out


def _digest(a: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(str(a.dtype).encode())
    h.update(str(a.shape).encode())
    h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def save_arrays(path: str | os.PathLike, arrays: dict[str, Any], *, fmt: str, version: int,
                metadata: dict | None = None) -> Path:
    """Save named arrays atomically as ``.npz`` with a checksummed JSON header.

    Args:
      arrays: name -> array-like (numeric or bool; object arrays are refused, nothing is pickled).
      fmt: the format's name (e.g. ``"arj.demo"``); ``version``: its integer version.
      metadata: JSON-serialisable extras stored in the header.
    """
    if _HEADER_KEY in arrays:
        raise ValueError(f"arrays: the name {_HEADER_KEY!r} is reserved")
    np_arrays = {}
    for k, v in arrays.items():
        a = np.asarray(v)
        if a.dtype == object:
            raise ValueError(f"arrays[{k!r}] has dtype object: expected a numeric or bool array")
        np_arrays[k] = a
    header = {"format": fmt, "version": int(version), "metadata": metadata or {},
              "arrays": {k: {"dtype": str(a.dtype), "shape": list(a.shape), "sha256": _digest(a)}
                         for k, a in np_arrays.items()}}
    buf = _io.BytesIO()
    np.savez(buf, **np_arrays, **{_HEADER_KEY: np.frombuffer(json.dumps(header, default=_json_default).encode(), np.uint8)})
    return atomic_write_bytes(path, buf.getvalue())


def load_arrays(path: str | os.PathLike, *, fmt: str, version: int | tuple[int, ...]):
    """Load a file written by ``save_arrays``; returns ``(arrays: dict[str, np.ndarray], metadata: dict)``.

    Raises ``FileFormatError`` (a ValueError) naming the file when it is missing pieces, truncated,
    fails a checksum, or holds another format or an unsupported version.
    """
    path = Path(path)
    versions = (version,) if isinstance(version, int) else tuple(version)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            if _HEADER_KEY not in z.files:
                raise FileFormatError(f"{path}: not an arj file (no header)")
            header = json.loads(bytes(z[_HEADER_KEY]).decode())
            arrays = {k: z[k] for k in z.files if k != _HEADER_KEY}
    except FileFormatError:
        raise
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError, json errors ...
        raise FileFormatError(f"{path}: corrupted or truncated file ({type(e).__name__}: {e})") from e
    if header.get("format") != fmt:
        raise FileFormatError(f"{path}: format {header.get('format')!r}, expected {fmt!r}")
    if header.get("version") not in versions:
        raise FileFormatError(f"{path}: version {header.get('version')!r}, expected one of {list(versions)}")
    expected = header.get("arrays", {})
    if set(expected) != set(arrays):
        raise FileFormatError(f"{path}: arrays {sorted(arrays)} do not match the header's {sorted(expected)}")
    for k, a in arrays.items():
        if _digest(a) != expected[k]["sha256"]:
            raise FileFormatError(f"{path}: checksum mismatch in array {k!r} (corrupted file)")
    return arrays, header.get("metadata", {})


def _flatten_named(tree):
    import jax

    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(tree)
    names = [jax.tree_util.keystr(p) or "root" for p, _ in leaves_with_path]
    return names, [np.asarray(v) for _, v in leaves_with_path], treedef


def save_pytree(path: str | os.PathLike, tree, *, fmt: str, version: int, metadata: dict | None = None) -> Path:
    """Save a pytree of arrays (a checkpoint). Leaf names are their key paths, e.g. ``[0]['w']``."""
    names, leaves, _ = _flatten_named(tree)
    return save_arrays(path, dict(zip(names, leaves)), fmt=fmt, version=version,
                       metadata={**(metadata or {}), "leaf_names": names})


def load_pytree(path: str | os.PathLike, template, *, fmt: str, version: int | tuple[int, ...]):
    """Load ``save_pytree``'s file into the structure of ``template`` (a pytree of arrays or
    ``jax.ShapeDtypeStruct``). Leaf names, shapes and dtypes must match: a checkpoint of another model
    raises ``FileFormatError`` saying which leaf differs. Returns ``(tree, metadata)``."""
    import jax

    arrays, meta = load_arrays(path, fmt=fmt, version=version)
    names, tmpl_leaves, treedef = _flatten_named(jax.tree_util.tree_map(
        lambda x: np.zeros(x.shape, x.dtype) if isinstance(x, jax.ShapeDtypeStruct) else x, template))
    if sorted(names) != sorted(arrays):
        missing = sorted(set(names) - set(arrays))
        extra = sorted(set(arrays) - set(names))
        raise FileFormatError(f"{path}: checkpoint does not match the model (missing {missing[:5]}, unexpected {extra[:5]})")
    out = []
    for n, t in zip(names, tmpl_leaves):
        a = arrays[n]
        if a.shape != t.shape or a.dtype != t.dtype:
            raise FileFormatError(f"{path}: leaf {n} is {a.dtype}{list(a.shape)}, the model expects {t.dtype}{list(t.shape)}")
        out.append(a)
    return jax.tree_util.tree_unflatten(treedef, out), meta
