"""Layer 0: atomic, validated, pickle-free files (recordings, checkpoints, results) and results folders.

* ``atomic_write_bytes`` / ``atomic_write_text`` / ``atomic_write_json``: write to a temporary file in the
  target folder, fsync, then ``os.replace``; a crash leaves either the old file or the new one. A new file
  gets the usual ``0666 & ~umask`` mode (a replaced file keeps its mode).
* ``save_arrays`` / ``load_arrays``: one ``.npz`` of named arrays plus a JSON header holding a format name,
  a version, the user's metadata and the dtype, shape and SHA-256 of every array.
* ``Schema`` (with ``Array`` and ``Value``): THE validation layer of every arj file format. A format states
  its arrays (exact dtype, shape with named dimensions, finiteness, bounds, a further check) and its header
  metadata (types, ranges, nested fields); ``save_arrays`` refuses to write what ``load_arrays`` would refuse
  to read, and ``load_arrays`` checks in this order, reading nothing it has not checked first:
  member names -> header (bounded, JSON object, format, version, metadata types) -> every array's declared
  dtype / shape / size against the schema and the size cap -> each member's own ``.npy`` header against the
  declaration -> the data (read into a buffer of the declared size, never more) -> SHA-256 -> values.
  Every problem is a ``FileFormatError`` naming the file and what is wrong; nothing is unpickled
  (only plain numeric / bool arrays are accepted).
* ``save_pytree`` / ``load_pytree``: a pytree of arrays (nested dicts / lists / tuples / NamedTuples
  flattened to named leaves) through ``save_arrays``; loading builds the schema from a template (names,
  dtypes, shapes; float leaves finite). ``read_header``: the checked metadata alone (nothing else inflated).
* ``append_jsonl`` / ``read_jsonl`` / ``repair_jsonl``: JSON-lines stores of records (one JSON object per
  line), with a torn last line (a killed writer) dropped and kept aside, never appended after.
* ``claim_out_dir``: a results folder for a new run that never mixes with, or replaces, earlier results.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import io as _io
import json
import math
import os
import stat
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "save_arrays", "load_arrays",
           "save_pytree", "load_pytree", "read_header", "read_version", "FileFormatError", "append_jsonl", "read_jsonl",
           "repair_jsonl", "Schema", "Array", "Value", "check_arrays", "check_value", "claim_out_dir",
           "OutDirError", "DEFAULT_MAX_BYTES", "MAX_HEADER_BYTES", "MAX_JSONL_LINE_BYTES"]

_HEADER_KEY = "__arj_header__"


DEFAULT_MAX_BYTES = 4 << 30        # array data one file may hold (bytes, all arrays together)
MAX_HEADER_BYTES = 16 << 20        # the JSON header of an .npz
MAX_JSONL_LINE_BYTES = 64 << 20    # one record of a JSON-lines store
_MAX_NDIM = 32
_DTYPE_KINDS = "biuf"              # bool, int, uint, float: what arj files hold (no object / void / str)


class FileFormatError(ValueError):
    """A file is corrupted, truncated, of another format or version, or does not match what was expected."""


class OutDirError(ValueError):
    """A results folder cannot be used (not empty, not a folder, not writable, an empty name)."""


def _umask() -> int:
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)  # not thread-safe, hence only where /proc is missing
    os.umask(old)
    return old


def _new_file_mode(path: Path) -> int:
    try:
        return stat.S_IMODE(path.stat().st_mode)   # a replaced file keeps its mode
    except OSError:
        return 0o666 & ~_umask()                  # a new one gets what open() would give it


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename). The file's mode is
    ``0666 & ~umask`` like any other new file (an existing file's mode is kept)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = _new_file_mode(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, mode)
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
    """Append one JSON line (an object) and fsync: a killed process loses at most the line being written.
    A torn last line left by an earlier killed writer is first set aside (``repair_jsonl``), so the new line
    never lands behind it."""
    if not isinstance(record, dict):
        raise TypeError(f"record is a {type(record).__name__}: expected a dict (one JSON object per line)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(record, default=_json_default) + "\n"
    repair_jsonl(path)
    with open(path, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def _scan_jsonl(path: Path, record: "Value | None", max_line_bytes: int):
    """``(records, good_end, torn)``: the records (checked against ``record``), the byte offset where the last
    good line ends, and the torn last line's bytes (b"" if none). ``FileFormatError`` for any other bad line."""
    out: list[dict] = []
    good_end, pos, bad = 0, 0, None  # bad: (line number, message, start offset) of an unparsable line
    torn = b""
    with open(path, "rb") as f:
        k = 0
        while True:
            raw = f.readline(max_line_bytes + 1)
            if not raw:
                break
            k += 1
            start, pos = pos, pos + len(raw)
            if bad is not None:
                if raw.strip():  # more data after an unparsable line: it is not a torn last line
                    raise FileFormatError(f"{path}: line {bad[0]} {bad[1]}; every line must be one JSON object "
                                          f"-- move that line out of the file (the other lines are intact)")
                continue
            if len(raw) > max_line_bytes:
                bad = (k, f"is longer than {max_line_bytes} bytes", start)
                while raw and not raw.endswith(b"\n"):  # skip the rest of that line, bounded reads
                    raw = f.readline(max_line_bytes + 1)
                    pos += len(raw)
                continue
            if not raw.strip():
                good_end = pos if raw.endswith(b"\n") else good_end
                continue
            try:
                obj = json.loads(raw.decode("utf-8"))
            except (ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError, huge ints
                bad = (k, f"is not valid JSON ({type(e).__name__})", start)
                continue
            if not isinstance(obj, dict):
                raise FileFormatError(f"{path}: line {k} is a JSON {type(obj).__name__}, expected an object "
                                      "(one record per line) -- move that line out of the file")
            if record is not None:
                msg = check_value(obj, record, "record")
                if msg:
                    raise FileFormatError(f"{path}: line {k}: {msg} -- move that line out of the file")
            out.append(obj)
            good_end = pos
    if bad is not None:
        torn = _read_range(path, bad[2], pos - bad[2])
    return out, good_end, torn


def _read_range(path: Path, start: int, n: int) -> bytes:
    with open(path, "rb") as f:
        f.seek(start)
        return f.read(min(n, MAX_JSONL_LINE_BYTES))


def read_jsonl(path: str | os.PathLike, record: "Value | None" = None, *,
               max_line_bytes: int = MAX_JSONL_LINE_BYTES) -> list[dict]:
    """All records of a JSON-lines file ([] if it does not exist). A torn final line (a killed writer) is
    ignored; any other line that is not a JSON object (or fails ``record``, a ``Value`` schema of one record)
    raises ``FileFormatError`` naming the file and the line. Lines are read with a bounded length."""
    path = Path(path)
    if not path.exists():
        return []
    if not path.is_file():
        raise FileFormatError(f"{path}: is not a file (expected a JSON-lines file)")
    return _scan_jsonl(path, record, max_line_bytes)[0]


def repair_jsonl(path: str | os.PathLike, record: "Value | None" = None) -> bytes:
    """Make a JSON-lines file safe to append to: a torn last line (unparsable, e.g. a write cut off) is moved
    to ``PATH.torn`` (appended there, nothing is deleted) and the file is rewritten atomically without it; a
    last record without its newline gets one. Returns the bytes set aside (b"" when nothing was torn).
    Other bad lines raise ``FileFormatError`` (see ``read_jsonl``)."""
    path = Path(path)
    if not path.exists() or path.stat().st_size == 0:
        return b""
    if not path.is_file():
        raise FileFormatError(f"{path}: is not a file (expected a JSON-lines file)")
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        last = f.read(1)
    _, good_end, torn = _scan_jsonl(path, record, MAX_JSONL_LINE_BYTES)
    if not torn and last == b"\n":
        return b""
    with open(path, "rb") as f:
        good = f.read(good_end)
    if good and not good.endswith(b"\n"):
        good += b"\n"
    if torn:
        with open(path.with_name(path.name + ".torn"), "ab") as f:
            f.write(torn if torn.endswith(b"\n") else torn + b"\n")
    atomic_write_bytes(path, good)
    return torn


def _digest(a: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(str(a.dtype).encode())
    h.update(str(a.shape).encode())
    h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------- schemas

@dataclass(frozen=True)
class Array:
    """What one array of a file must be (an entry of ``Schema.arrays``).

    dtype: the exact dtype name, native byte order (``"float32"``, ``"bool"``), or a tuple of accepted names;
      nothing is cast on load (uint16 millimetres are not float32 metres).
    shape: one entry per axis, exactly that many axes: an int (that length), a name (a *dimension*: every axis
      of the file with that name has the same length, within ``Schema.dims``) or None (any length).
    finite: every value is finite. Otherwise NaN / inf are allowed (e.g. "no reading") and the bounds apply
      to the finite values only.
    ge / gt / le / lt: bounds on every (finite) value.
    check: ``check(a) -> str | None``, a further test of the (already typed and shaped) array, returning what
      is wrong (e.g. "is not a rigid transform") or None.
    doc: the array's meaning and unit, quoted in messages.
    """

    dtype: str | tuple[str, ...]
    shape: tuple
    finite: bool = False
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    check: Callable[[np.ndarray], str | None] | None = None
    doc: str = ""

    def dtypes(self) -> tuple[str, ...]:
        return (self.dtype,) if isinstance(self.dtype, str) else tuple(self.dtype)


@dataclass(frozen=True)
class Value:
    """What one JSON value (header metadata, a record of a JSON-lines store, a field of either) must be.

    type: ``str``, ``int`` (bool refused), ``float`` (an int is accepted; must be finite unless
      ``finite=False``), ``bool``, ``list``, ``dict``, a tuple of these, or None (any JSON value).
    optional: the field may be absent; nullable: it may be ``null``.
    ge / gt / le / lt: bounds (numbers); choices: the allowed values; min_len / max_len: of a str / list / dict.
    items: the ``Value`` of every list item; fields: name -> ``Value`` of a dict's fields (other fields are
      allowed unless ``extra=False``).
    check: ``check(value) -> str | None``, a further test returning what is wrong.
    """

    type: Any = None
    optional: bool = False
    nullable: bool = False
    finite: bool = True
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple | None = None
    min_len: int | None = None
    max_len: int | None = None
    items: "Value | None" = None
    fields: Mapping[str, "Value"] | None = None
    extra: bool = True
    check: Callable[[Any], str | None] | None = None


@dataclass(frozen=True)
class Schema:
    """A file format's content: ``arrays`` (name -> ``Array``; exactly these names; None: any names),
    ``metadata`` (name -> ``Value`` of the header's metadata fields; other fields are allowed), ``dims``
    (dimension name -> (min, max) length, inclusive; default (0, 2**31)), ``max_bytes`` (all arrays together),
    ``check(arrays, metadata) -> str | None`` (a test across arrays, run last), ``item`` (the word for one
    array in messages, e.g. "leaf")."""

    arrays: Mapping[str, Array] | None = None
    metadata: Mapping[str, Value] = field(default_factory=dict)
    dims: Mapping[str, tuple[int, int]] = field(default_factory=dict)
    max_bytes: int = DEFAULT_MAX_BYTES
    check: Callable[[dict, dict], str | None] | None = None
    item: str = "array"


_OPS = {">=": lambda x, b: x >= b, ">": lambda x, b: x > b, "<=": lambda x, b: x <= b, "<": lambda x, b: x < b}
_TYPE_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false", list: "a list",
               dict: "an object", type(None): "null"}


def _type_ok(v, tp) -> bool:
    if tp is int:
        return isinstance(v, int) and not isinstance(v, bool)
    if tp is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if tp is list:
        return isinstance(v, (list, tuple))
    return isinstance(v, tp)


def _short(v, n: int = 60) -> str:
    try:
        r = repr(v)
    except Exception:  # noqa: BLE001 - a value too odd to print
        r = f"<{type(v).__name__}>"
    return r if len(r) <= n else r[: n - 3] + "..."


def check_value(v, spec: Value, where: str) -> str | None:
    """What is wrong with JSON value ``v`` against ``spec`` (a message starting with ``where``), or None."""
    if v is None and spec.nullable:
        return None
    if spec.type is not None:
        types = spec.type if isinstance(spec.type, tuple) else (spec.type,)
        if not any(_type_ok(v, t) for t in types):
            want = " or ".join(_TYPE_NAMES.get(t, getattr(t, "__name__", str(t))) for t in types)
            return f"{where} is {_short(v)} ({type(v).__name__}), expected {want}"
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        try:
            fv = float(v)
        except OverflowError:
            return f"{where} = {_short(v)} is too large"
        if spec.finite and not math.isfinite(fv):
            return f"{where} = {v!r}, expected a finite number"
        for op, bound in ((">=", spec.ge), (">", spec.gt), ("<=", spec.le), ("<", spec.lt)):
            if bound is not None and not _OPS[op](fv, bound):
                return f"{where} = {v!r} is out of range, expected {op} {bound}"
    if spec.choices is not None and v not in spec.choices:
        return f"{where} = {_short(v)}, expected one of {list(spec.choices)}"
    if isinstance(v, (str, list, tuple, dict)):
        if spec.min_len is not None and len(v) < spec.min_len:
            return f"{where} has {len(v)} item(s)/character(s), expected at least {spec.min_len}"
        if spec.max_len is not None and len(v) > spec.max_len:
            return f"{where} has {len(v)} item(s)/character(s), expected at most {spec.max_len}"
    if spec.items is not None and isinstance(v, (list, tuple)):
        for i, x in enumerate(v):
            msg = check_value(x, spec.items, f"{where}[{i}]")
            if msg:
                return msg
    if spec.fields is not None and isinstance(v, dict):
        for name, sub in spec.fields.items():
            if name not in v:
                if not sub.optional:
                    return f"{where}.{name} is missing"
                continue
            msg = check_value(v[name], sub, f"{where}.{name}")
            if msg:
                return msg
        if not spec.extra:
            unknown = sorted(str(k) for k in v if k not in spec.fields)
            if unknown:
                return f"{where} has unknown field(s) {unknown[:5]}; valid: {list(spec.fields)}"
    if spec.check is not None:
        msg = spec.check(v)
        if msg:
            return f"{where} {msg}"
    return None


def _fmt_shape(dt, shape) -> str:
    return f"{dt}[{', '.join(str(s) for s in shape)}]"


def _declared_problem(schema: Schema, declared: Mapping[str, tuple[np.dtype, tuple]]) -> str | None:
    """Names, dtypes, shapes (with dimensions) and the total size of the arrays as declared (nothing read)."""
    if schema.arrays is not None:
        missing = [n for n in schema.arrays if n not in declared]
        extra = [n for n in declared if n not in schema.arrays]
        if missing or extra:
            return (f"the {schema.item} names do not match: missing {missing[:5]}, unexpected {extra[:5]} "
                    f"(expected {list(schema.arrays)[:12]})")
    dims: dict[str, tuple[int, str]] = {}
    total = 0
    for name, (dt, shape) in declared.items():
        if dt.kind not in _DTYPE_KINDS or dt.fields is not None or dt.subdtype is not None:
            return f"{schema.item} {name!r} has dtype {dt.str!r}: expected a plain bool, integer or float dtype"
        total += math.prod(shape) * dt.itemsize
        if schema.arrays is None:
            continue
        spec = schema.arrays[name]
        doc = f" ({spec.doc})" if spec.doc else ""
        want = _fmt_shape("|".join(spec.dtypes()), ["?" if d is None else d for d in spec.shape])
        if str(dt) not in spec.dtypes():
            return f"{schema.item} {name!r} is {_fmt_shape(dt, shape)}, expected {want}{doc}: dtype {dt} is not accepted"
        if len(shape) != len(spec.shape):
            return f"{schema.item} {name!r} is {_fmt_shape(dt, shape)}, expected {want}{doc}: {len(shape)} axes, not {len(spec.shape)}"
        for ax, (n, d) in enumerate(zip(shape, spec.shape)):
            if isinstance(d, int) and not isinstance(d, bool) and n != d:
                return f"{schema.item} {name!r} is {_fmt_shape(dt, shape)}, expected {want}{doc}"
            if isinstance(d, str):
                lo, hi = schema.dims.get(d, (0, 2 ** 31))
                if not lo <= n <= hi:
                    return f"{schema.item} {name!r} is {_fmt_shape(dt, shape)}: {d} = {n}, expected {lo} <= {d} <= {hi}"
                if d in dims and dims[d][0] != n:
                    return (f"{schema.item} {name!r} is {_fmt_shape(dt, shape)} but {dims[d][1]!r} has {d} = "
                            f"{dims[d][0]}: expected {want}{doc}")
                dims.setdefault(d, (n, name))
    if total > schema.max_bytes:
        return f"its arrays declare {total} bytes, more than the {schema.max_bytes} allowed"
    return None


def _values_problem(schema: Schema, arrays: Mapping[str, np.ndarray]) -> str | None:
    for name, a in arrays.items():
        if a.dtype == np.bool_ and a.size and a.view(np.uint8).max() > 1:
            return f"{schema.item} {name!r} is bool but holds bytes other than 0 / 1"
        if schema.arrays is None:
            continue
        spec = schema.arrays[name]
        doc = f" ({spec.doc})" if spec.doc else ""
        if a.dtype.kind == "f" and a.size:
            fin = np.isfinite(a)
            if spec.finite and not fin.all():
                return f"{schema.item} {name!r}{doc} holds NaN or inf, expected finite values"
            vals = a if spec.finite or fin.all() else a[fin]
        else:
            vals = a
        if vals.size:
            for op, bound in ((">=", spec.ge), (">", spec.gt), ("<=", spec.le), ("<", spec.lt)):
                if bound is None:
                    continue
                ok = _OPS[op](vals, bound)
                if not ok.all():
                    bad = vals[~ok].flat[0]
                    return f"{schema.item} {name!r}{doc} holds {bad!r}, expected values {op} {bound}"
        if spec.check is not None:
            msg = spec.check(a)
            if msg:
                return f"{schema.item} {name!r}{doc} {msg}"
    return None


def _metadata_problem(schema: Schema, metadata) -> str | None:
    return check_value(metadata, Value(dict, fields=dict(schema.metadata)), "metadata")


def check_arrays(schema: Schema, arrays: Mapping[str, Any], metadata: dict | None = None) -> None:
    """Check in-memory ``arrays`` (name -> array) and ``metadata`` against ``schema`` exactly as
    ``load_arrays`` checks a file; ``ValueError`` saying what is wrong (what ``save_arrays`` refuses to write)."""
    arrs = {k: np.asarray(v) for k, v in arrays.items()}
    for k, a in arrs.items():
        if a.dtype == object:
            raise ValueError(f"{schema.item} {k!r} has dtype object: expected a numeric or bool array")
    msg = (_declared_problem(schema, {k: (a.dtype, a.shape) for k, a in arrs.items()})
           or _metadata_problem(schema, metadata if metadata is not None else {})
           or _values_problem(schema, arrs)
           or (schema.check(arrs, metadata or {}) if schema.check is not None else None))
    if msg:
        raise ValueError(msg)


# ----------------------------------------------------------------------------------------------- .npz files

def save_arrays(path: str | os.PathLike, arrays: dict[str, Any], *, fmt: str, version: int,
                metadata: dict | None = None, schema: Schema | None = None) -> Path:
    """Save named arrays atomically as ``.npz`` with a checksummed JSON header.

    Args:
      arrays: name -> array-like (numeric or bool; object arrays are refused, nothing is pickled).
      fmt: the format's name (e.g. ``"arj.demo"``); ``version``: its integer version.
      metadata: JSON-serialisable extras stored in the header.
      schema: the format's ``Schema``: what it would refuse to load is refused here (``ValueError``).
    """
    if _HEADER_KEY in arrays:
        raise ValueError(f"arrays: the name {_HEADER_KEY!r} is reserved")
    np_arrays = {}
    for k, v in arrays.items():
        a = np.asarray(v)
        if a.dtype == object:
            raise ValueError(f"arrays[{k!r}] has dtype object: expected a numeric or bool array")
        np_arrays[k] = a
    if schema is not None:
        try:
            check_arrays(schema, np_arrays, metadata or {})
        except ValueError as e:
            raise ValueError(f"{path}: not saved, {fmt} content is invalid: {e}") from e
    header = {"format": fmt, "version": int(version), "metadata": metadata or {},
              "arrays": {k: {"dtype": str(a.dtype), "shape": list(a.shape), "sha256": _digest(a)}
                         for k, a in np_arrays.items()}}
    buf = _io.BytesIO()
    np.savez(buf, **np_arrays, **{_HEADER_KEY: np.frombuffer(json.dumps(header, default=_json_default).encode(), np.uint8)})
    return atomic_write_bytes(path, buf.getvalue())


def _check_path(path: Path, max_bytes: int) -> None:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise FileFormatError(f"{path}: is a folder or not a regular file, expected an arj .npz file")
    size = path.stat().st_size
    if size > max_bytes + MAX_HEADER_BYTES + (64 << 20):
        raise FileFormatError(f"{path}: {size} bytes, more than an arj file may hold ({max_bytes} bytes of arrays)")


def _read_npy(z: zipfile.ZipFile, info: zipfile.ZipInfo, name: str, dt: np.dtype, shape: tuple, path: Path,
              item: str) -> np.ndarray:
    """One member, checked against its declared dtype / shape BEFORE its data is read; the data is read into
    a buffer of exactly the declared size (a member that inflates to more is refused, never inflated)."""
    nbytes = math.prod(shape) * dt.itemsize
    with z.open(info) as fp:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            m_shape, fortran, m_dt = np.lib.format.read_array_header_1_0(fp)
        elif version == (2, 0):
            m_shape, fortran, m_dt = np.lib.format.read_array_header_2_0(fp)
        else:
            raise FileFormatError(f"{path}: {item} {name!r} uses .npy version {version}, expected 1.0 or 2.0")
        if m_dt != dt or tuple(m_shape) != tuple(shape):
            raise FileFormatError(f"{path}: {item} {name!r} is stored as {_fmt_shape(m_dt, m_shape)} but the header "
                                  f"declares {_fmt_shape(dt, shape)}")
        data_bytes = info.file_size - fp.tell()
        if data_bytes != nbytes:
            raise FileFormatError(f"{path}: {item} {name!r} holds {data_bytes} bytes of data, its shape "
                                  f"{_fmt_shape(dt, shape)} needs {nbytes} (corrupted or crafted file)")
        buf = np.empty(nbytes, np.uint8)
        off = 0
        while off < nbytes:
            chunk = fp.read(min(nbytes - off, 1 << 24))
            if not chunk:
                raise FileFormatError(f"{path}: {item} {name!r} is truncated ({off} of {nbytes} bytes)")
            buf[off:off + len(chunk)] = np.frombuffer(chunk, np.uint8)
            off += len(chunk)
    return buf.view(dt).reshape(shape, order="F" if fortran else "C")


def _open_header(z: zipfile.ZipFile, path: Path, fmt: str, versions: tuple[int, ...], schema: Schema):
    """Member names and the header (format, version, metadata types, declared arrays), checked; nothing but
    the (bounded) header is inflated. Returns ``(header, declared {name: (dtype, shape, sha256)}, members)``."""
    members: dict[str, zipfile.ZipInfo] = {}
    for info in z.infolist():
        name = info.filename
        if info.is_dir() or not name.endswith(".npy"):
            raise FileFormatError(f"{path}: member {_short(name)} is not an .npy array: not an arj file")
        if name[:-4] in members:
            raise FileFormatError(f"{path}: member {_short(name)} appears twice (crafted file)")
        members[name[:-4]] = info
    if _HEADER_KEY not in members:
        raise FileFormatError(f"{path}: not an arj file (no header)")
    hinfo = members.pop(_HEADER_KEY)
    if hinfo.file_size > MAX_HEADER_BYTES + 4096:
        raise FileFormatError(f"{path}: header of {hinfo.file_size} bytes, more than the {MAX_HEADER_BYTES} allowed")
    with z.open(hinfo) as fp:
        version = np.lib.format.read_magic(fp)
        reader = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}.get(version)
        if reader is None:
            raise FileFormatError(f"{path}: header uses .npy version {version}")
        h_shape, _, h_dt = reader(fp)
    if h_dt != np.uint8 or len(h_shape) != 1:
        raise FileFormatError(f"{path}: header is {_fmt_shape(h_dt, h_shape)}, expected uint8[n] (JSON text)")
    raw = _read_npy(z, hinfo, "header", h_dt, tuple(h_shape), path, "the")
    try:
        header = json.loads(raw.tobytes().decode("utf-8"))
    except (ValueError, RecursionError) as e:
        raise FileFormatError(f"{path}: header is not valid JSON ({type(e).__name__})") from e
    if not isinstance(header, dict):
        raise FileFormatError(f"{path}: header is a JSON {type(header).__name__}, expected an object")
    if header.get("format") != fmt:
        raise FileFormatError(f"{path}: format {_short(header.get('format'))}, expected {fmt!r}")
    ver = header.get("version")
    if not _type_ok(ver, int) or ver not in versions:
        raise FileFormatError(f"{path}: version {_short(ver)}, expected one of {list(versions)}")
    if not isinstance(header.get("metadata", {}), dict):
        raise FileFormatError(f"{path}: header metadata is {_short(header.get('metadata'))}, expected an object")
    entries = header.get("arrays")
    if not isinstance(entries, dict):
        raise FileFormatError(f"{path}: header 'arrays' is {_short(entries)}, expected an object")
    declared = {}
    for name, e in entries.items():
        ok = (isinstance(e, dict) and isinstance(e.get("dtype"), str) and isinstance(e.get("shape"), list)
              and len(e["shape"]) <= _MAX_NDIM and all(_type_ok(n, int) and 0 <= n < 2 ** 62 for n in e["shape"])
              and isinstance(e.get("sha256"), str) and len(e["sha256"]) == 64)
        if not ok:
            raise FileFormatError(f"{path}: header entry of array {_short(name)} is {_short(e)}, expected "
                                  "{dtype: str, shape: [int >= 0, ...], sha256: 64 hex digits}")
        try:
            dt = np.dtype(e["dtype"])
        except Exception as err:  # noqa: BLE001 - TypeError / ValueError / SyntaxError of a crafted name
            raise FileFormatError(f"{path}: array {_short(name)} has an unknown dtype {_short(e['dtype'])}") from err
        declared[name] = (dt, tuple(e["shape"]), e["sha256"])
    if set(declared) != set(members):
        raise FileFormatError(f"{path}: arrays {sorted(members)[:12]} do not match the header's {sorted(declared)[:12]}")
    msg = (_declared_problem(schema, {k: (dt, sh) for k, (dt, sh, _) in declared.items()})
           or _metadata_problem(schema, header.get("metadata", {})))
    if msg:
        raise FileFormatError(f"{path}: {msg}")
    return header, declared, members


def _load(path, fmt: str, version, schema: Schema | None, max_bytes: int | None, header_only: bool):
    path = Path(path)
    versions = (version,) if isinstance(version, int) else tuple(version)
    schema = schema if schema is not None else Schema()
    if max_bytes is not None:
        schema = Schema(schema.arrays, schema.metadata, schema.dims, int(max_bytes), schema.check, schema.item)
    _check_path(path, schema.max_bytes)
    try:
        with zipfile.ZipFile(path) as z:
            header, declared, members = _open_header(z, path, fmt, versions, schema)
            if header_only:
                return {}, header.get("metadata", {})
            arrays = {}
            for name in members:
                dt, shape, sha = declared[name]
                a = _read_npy(z, members[name], name, dt, shape, path, schema.item)
                if _digest(a) != sha:
                    raise FileFormatError(f"{path}: checksum mismatch in {schema.item} {name!r} (corrupted file)")
                arrays[name] = a
    except FileFormatError:
        raise
    except (MemoryError, KeyboardInterrupt):
        raise
    except Exception as e:  # noqa: BLE001 - zipfile.BadZipFile, EOFError, zlib.error, npy header errors ...
        raise FileFormatError(f"{path}: corrupted or truncated file ({type(e).__name__}: {_short(str(e), 200)})") from e
    meta = header.get("metadata", {})
    msg = _values_problem(schema, arrays) or (schema.check(arrays, meta) if schema.check is not None else None)
    if msg:
        raise FileFormatError(f"{path}: {msg}")
    return arrays, meta


def load_arrays(path: str | os.PathLike, *, fmt: str, version: int | tuple[int, ...], schema: Schema | None = None,
                max_bytes: int | None = None):
    """Load a file written by ``save_arrays``; returns ``(arrays: dict[str, np.ndarray], metadata: dict)``.

    ``schema``: the format's ``Schema`` (names, dtypes, shapes, values, metadata); without one only the
    container is checked (any plain numeric arrays). ``max_bytes``: cap on the arrays' total size (default
    the schema's, 4 GiB). Checks run before the data they protect is read (see the module docstring).
    Raises ``FileNotFoundError`` for a missing file and ``FileFormatError`` (a ValueError) naming the file
    for everything else: a folder, a foreign or crafted zip, a truncated member, a checksum mismatch, another
    format or an unsupported version, a header that is not a JSON object, anything the schema refuses."""
    return _load(path, fmt, version, schema, max_bytes, header_only=False)


def read_header(path: str | os.PathLike, *, fmt: str, version: int | tuple[int, ...],
                metadata: Mapping[str, Value] | None = None) -> dict:
    """The metadata of an ``save_arrays`` file, checked against ``metadata`` (name -> ``Value``) along with
    the container, format and version, without inflating any array. ``FileFormatError`` as ``load_arrays``."""
    return _load(path, fmt, version, Schema(metadata=dict(metadata or {})), None, header_only=True)[1]


def read_version(path: str | os.PathLike, *, fmt: str, version: int | tuple[int, ...]) -> int:
    """The format version of a ``save_arrays`` file, one of ``version``, checked with the container and the
    format without inflating any array (for a reader of several versions, which then loads with that version's
    schema). ``FileFormatError`` as ``load_arrays``."""
    path = Path(path)
    versions = (version,) if isinstance(version, int) else tuple(version)
    _check_path(path, DEFAULT_MAX_BYTES)
    try:
        with zipfile.ZipFile(path) as z:
            header, _, _ = _open_header(z, path, fmt, versions, Schema())
    except FileFormatError:
        raise
    except (MemoryError, KeyboardInterrupt):
        raise
    except Exception as e:  # noqa: BLE001 - as _load
        raise FileFormatError(f"{path}: corrupted or truncated file ({type(e).__name__}: {_short(str(e), 200)})") from e
    return int(header["version"])


def _flatten_named(tree):
    import jax

    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(tree)
    names = [jax.tree_util.keystr(p) or "root" for p, _ in leaves_with_path]
    return names, [v for _, v in leaves_with_path], treedef


def save_pytree(path: str | os.PathLike, tree, *, fmt: str, version: int, metadata: dict | None = None) -> Path:
    """Save a pytree of arrays (a checkpoint). Leaf names are their key paths, e.g. ``[0]['w']``."""
    names, leaves, _ = _flatten_named(tree)
    return save_arrays(path, dict(zip(names, [np.asarray(v) for v in leaves])), fmt=fmt, version=version,
                       metadata={**(metadata or {}), "leaf_names": names})


def load_pytree(path: str | os.PathLike, template, *, fmt: str, version: int | tuple[int, ...],
                metadata: Mapping[str, Value] | None = None, max_bytes: int | None = None):
    """Load ``save_pytree``'s file into the structure of ``template`` (a pytree of arrays or
    ``jax.ShapeDtypeStruct``). The schema comes from the template: exactly its leaf names, each leaf's dtype
    and shape (checked before any data is read), float leaves finite; ``metadata`` (name -> ``Value``) checks
    the header's metadata. A checkpoint of another model raises ``FileFormatError`` saying which leaf
    differs. Returns ``(tree, metadata)``."""
    import jax

    names, tmpl_leaves, treedef = _flatten_named(template)
    spec = {}
    for n, t in zip(names, tmpl_leaves):
        dt = np.dtype(t.dtype)
        spec[n] = Array(dtype=str(dt), shape=tuple(int(s) for s in t.shape), finite=dt.kind == "f")
    schema = Schema(arrays=spec, metadata=dict(metadata or {}), item="leaf")
    arrays, meta = load_arrays(path, fmt=fmt, version=version, schema=schema, max_bytes=max_bytes)
    return jax.tree_util.tree_unflatten(treedef, [arrays[n] for n in names]), meta


# ----------------------------------------------------------------------------------------------- results folders

def claim_out_dir(path: str | os.PathLike, *, force: bool = False, unique: bool = False, what: str = "--out") -> Path:
    """A results folder for a new run that cannot mix with earlier results; returns it, created and empty.

    * ``""`` is refused (it would mean the current folder); so is a path that exists and is not a folder.
    * A missing or empty folder is used as is.
    * A non-empty folder: with ``unique`` (a default name), the first free ``PATH-2``, ``PATH-3``, ... is used
      instead; with ``force``, the earlier folder is renamed to ``PATH.replaced-YYYYmmdd-HHMMSS`` (nothing is
      deleted; refused for the current folder or one above it) and a fresh ``PATH`` is made; otherwise
      ``OutDirError`` naming a few of its files.
    * A folder that cannot be created or written raises ``OutDirError`` with the system's reason.
    """
    if str(path).strip() == "":
        raise OutDirError(f"{what} '': expected a folder name (use '.' explicitly for the current folder)")
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise OutDirError(f"{what} {out}: exists and is not a folder")
    try:
        if out.is_dir() and any(out.iterdir()):
            if unique:
                k = 2
                while (cand := out.with_name(f"{out.name}-{k}")).exists():
                    k += 1
                out = cand
            elif force:
                here = Path.cwd().resolve()
                if out.resolve() == here or out.resolve() in here.parents:
                    raise OutDirError(f"{what} {out}: is the current folder (or holds it); --force will not move it "
                                      "away, choose a sub-folder")
                stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
                k, backup = 1, out.with_name(f"{out.name}.replaced-{stamp}")
                while backup.exists():
                    k += 1
                    backup = out.with_name(f"{out.name}.replaced-{stamp}-{k}")
                os.rename(out, backup)
                print(f"arj: --force: the earlier contents of {out} are now in {backup}", flush=True)
            else:
                names = sorted(p.name for p in out.iterdir())
                shown = ", ".join(names[:5]) + (f", ... ({len(names)} entries)" if len(names) > 5 else "")
                raise OutDirError(f"{what} {out}: already holds {shown}; choose a new folder, or pass --force to "
                                  "move the earlier contents aside (to a .replaced-TIMESTAMP folder) first")
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".arj-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OutDirError:
        raise
    except OSError as e:
        raise OutDirError(f"{what} {out}: cannot use this folder ({e.strerror or e})") from e
    return out
