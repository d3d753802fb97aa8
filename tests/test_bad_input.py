"""Bad input, tried as a hostile user would (issue 18), end to end through the public entry points.

Every input here is crafted by the test itself: demo files that break the ``arj.demo`` format (dtypes, shapes,
values, metadata), malformed and foreign files, a small file whose declared shapes would take tens of GB,
non-finite camera poses and intrinsics, a demo recorded at another control period, config and override
errors, results folders that already hold a run, and a sweep store with a torn last line. Two hypothesis
properties feed random corruptions to ``load_demo`` / ``load_pytree``: the answer is a ``FileFormatError`` or
exactly what was written, never another exception. What arj checks is summarised in ``docs/bad_input.md``.
"""
from __future__ import annotations

import io
import json
import os
import time
import tracemalloc
import zipfile
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from arj import cli, sweep
from arj.config import ConfigError, apply_overrides, load_config, read_toml
from arj.experiments._main import prepare_out_dir
from arj.experiments.uq1d import Uq1dConfig
from arj.geometry import HeightmapSpec, Intrinsics, fuse_heightmap, rot_x
from arj.imitation.demo import (DEMO_FORMAT, DEMO_VERSION, MAX_LINEAR_SPEED, load_demo, make_demo, save_demo)
from arj.io import (FileFormatError, OutDirError, append_jsonl, atomic_write_json, claim_out_dir, load_arrays,
                    load_pytree, read_jsonl, repair_jsonl, save_arrays, save_pytree)

# ------------------------------------------------------------------------------------------------ helpers

K = Intrinsics(fx=20.0, fy=20.0, cx=7.5, cy=5.5, width=16, height=12)
SPEC = HeightmapSpec.square(0.2, pixel_size=0.02, z_max=0.3)   # 10 x 10 cells


def _scan():
    """Two 16x12 frames looking straight down from 0.5 m at a 0.1 m high box: float32 depths, poses."""
    depths = np.full((2, 12, 16), 0.5, np.float32)
    depths[:, 4:8, 5:11] = 0.4
    T = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    T[:, :3, :3] = np.asarray(rot_x(np.pi), np.float32)[:3, :3]
    T[:, 2, 3] = 0.5
    return depths, T


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    """A valid ``arj.demo`` file and ``(arrays, metadata)`` as stored."""
    depths, T = _scan()
    actions = np.zeros((5, 7), np.float32)
    actions[:, 0] = 0.1
    demo = make_demo("mug", depths, T, K, SPEC, np.eye(4, dtype=np.float32), actions, 0.05)
    assert demo.v_demo > 0
    path = save_demo(tmp_path_factory.mktemp("demo") / "demo.npz", demo)
    arrays, meta = load_arrays(path, fmt=DEMO_FORMAT, version=DEMO_VERSION)
    return path, arrays, meta


def _write_demo(path, arrays, meta):
    """Write ``arrays`` / ``meta`` as an arj.demo container WITHOUT the format's checks (a foreign writer)."""
    return save_arrays(path, arrays, fmt=DEMO_FORMAT, version=DEMO_VERSION, metadata=meta)


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, a, allow_pickle=True)
    return buf.getvalue()


def _npy_claiming(dtype, shape, payload: bytes) -> bytes:
    """A .npy member whose own header claims ``dtype[shape]`` but holds only ``payload``."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": np.dtype(dtype).str, "fortran_order": False,
                                               "shape": tuple(shape)})
    return buf.getvalue() + payload


def _zip(path, members: dict[str, bytes], compress=zipfile.ZIP_STORED):
    with zipfile.ZipFile(path, "w", compress) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def _header(arrays: dict, fmt=DEMO_FORMAT, version=DEMO_VERSION, metadata=None, **declared) -> bytes:
    """The npy member of an arj JSON header for ``arrays`` (``declared`` overrides name -> (dtype, shape))."""
    entries = {k: {"dtype": str(a.dtype), "shape": list(a.shape), "sha256": "0" * 64} for k, a in arrays.items()}
    for k, (dt, shape) in declared.items():
        entries[k] = {"dtype": dt, "shape": list(shape), "sha256": "0" * 64}
    h = {"format": fmt, "version": version, "metadata": metadata or {}, "arrays": entries}
    return _npy(np.frombuffer(json.dumps(h).encode(), np.uint8))


def _refused(path, *needles, loader=load_demo):
    """``loader(path)`` raises FileFormatError whose message names the file and holds every needle."""
    with pytest.raises(FileFormatError) as e:
        loader(path)
    msg = str(e.value)
    assert str(path) in msg, msg
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"
    return msg


# ------------------------------------------------------------------------------- 2. the demo format


def test_valid_demo_round_trips_exactly(demo_file):
    path, arrays, meta = demo_file
    d = load_demo(path)
    assert d.task == "mug" and d.control_dt == 0.05 and d.intrinsics == K
    assert d.depths.dtype == np.float32 and np.array_equal(d.depths, arrays["depths"])


def _bad_mm_depths(a):
    a["depths"] = np.round(a["depths"] * 1000).astype(np.uint16)   # millimetres, as a RealSense writes them


def _extra_leading_dim(a):
    a["X_demo_start"] = np.stack([a["X_demo_start"]] * 2)


def _set(name, idx, value):
    def f(a):
        a[name] = a[name].copy()
        a[name][idx] = value
    return f


@pytest.mark.parametrize("mutate, needles", [
    (_bad_mm_depths, ("'depths'", "uint16", "float32")),
    (_extra_leading_dim, ("'X_demo_start'", "[2, 4, 4]", "3 axes")),
    (_set("intrinsics", 0, np.nan), ("'intrinsics'", "NaN")),
    (_set("intrinsics", 1, -20.0), ("'intrinsics'", "fy=")),
    (_set("intrinsics", 4, 16.5), ("'intrinsics'", "width")),
    (lambda a: a.update(intrinsics=np.zeros((6, 6))), ("'intrinsics'", "[6, 6]")),
    (_set("gripper_box", (0, 1), np.nan), ("'gripper_box'", "NaN")),
    (_set("actions", (2, 0), 1e30), ("'actions'", "row 2", "m/s")),
    (_set("actions", (1, 1), 1.01 * MAX_LINEAR_SPEED), ("'actions'", "row 1", "(velocities in m/s, not mm/s?)")),
    (_set("actions", (3, 5), 400.0), ("'actions'", "row 3", "rad/s")),
    (_set("actions", (0, 6), 3.0), ("'actions'", "gripper command")),
    (_set("depths", (0, 0, 0), -0.5), ("'depths'", "-0.5")),
    (_set("T_world_cam", (1, 0, 0), 2.0), ("'T_world_cam'", "rigid")),
    (_set("h_demo", (0, 0), np.inf), ("'h_demo'", "inf")),
    (lambda a: a.update(seen=a["seen"].astype(np.uint8)), ("'seen'", "uint8")),
    (lambda a: a.update(spec=a["spec"][[1, 0, 2, 3, 4, 5, 6]]), ("'spec'", "HeightmapSpec")),
    (lambda a: a.update(depths=a["depths"][:, :, :8]), ("depths.shape", "intrinsics")),
    (lambda a: a.pop("gripper_box"), ("missing ['gripper_box']",)),
    (lambda a: a.update(extra=np.zeros(3)), ("unexpected ['extra']",)),
])
def test_demo_arrays_are_checked_on_load(tmp_path, demo_file, mutate, needles):
    _, arrays, meta = demo_file
    arrays = dict(arrays)
    mutate(arrays)
    _refused(_write_demo(tmp_path / "bad.npz", arrays, meta), *needles)


@pytest.mark.parametrize("field, value, needle", [
    ("control_dt", None, "metadata.control_dt is None"),
    ("control_dt", "0.05", "metadata.control_dt is '0.05'"),
    ("control_dt", 0.0, "out of range"),
    ("control_dt", float("nan"), "finite"),
    ("control_dt", True, "metadata.control_dt is True"),
    ("task", "", "metadata.task"),
    ("v_demo", 3, "disagrees with h_demo"),
    ("v_demo", 10 ** 40, "disagrees with h_demo"),
    ("object_threshold", [0.005], "metadata.object_threshold"),
])
def test_demo_metadata_types_and_ranges(tmp_path, demo_file, field, value, needle):
    _, arrays, meta = demo_file
    _refused(_write_demo(tmp_path / "bad.npz", arrays, {**meta, field: value}), needle)


def test_values_inside_the_bounds_load(tmp_path, demo_file):
    """The checks are bounds, not a fingerprint of one file: a fast but plausible demo loads unchanged."""
    _, arrays, meta = demo_file
    arrays = dict(arrays, actions=arrays["actions"].copy())
    arrays["actions"][1, 1] = 0.99 * MAX_LINEAR_SPEED
    arrays["actions"][:, 6] = 1.0
    d = load_demo(_write_demo(tmp_path / "ok.npz", arrays, {**meta, "control_dt": 1, "task": "x" * 200}))
    assert np.array_equal(d.actions, arrays["actions"]) and d.control_dt == 1.0


def test_missing_metadata_field(tmp_path, demo_file):
    _, arrays, meta = demo_file
    meta = {k: v for k, v in meta.items() if k != "control_dt"}
    _refused(_write_demo(tmp_path / "bad.npz", arrays, meta), "control_dt is missing")


def test_bad_demo_is_not_saved_and_make_demo_refuses_nonreal(tmp_path, demo_file):
    path, _, _ = demo_file
    d = load_demo(path)
    with pytest.raises(ValueError, match="not saved.*actions"):
        save_demo(tmp_path / "x.npz", d._replace(actions=d.actions * 1000.0))
    with pytest.raises(ValueError, match="depths.*uint16"):
        save_demo(tmp_path / "x.npz", d._replace(depths=(d.depths * 1000).astype(np.uint16)))
    assert not (tmp_path / "x.npz").exists()
    depths, T = _scan()
    with pytest.raises(ValueError, match="depths has dtype complex"):
        make_demo("mug", depths.astype(np.complex64), T, K, SPEC, np.eye(4), np.zeros((1, 7)), 0.05)


# ------------------------------------------------------------------------------- 3. malformed files


def test_malformed_and_foreign_files(tmp_path, demo_file):
    path, arrays, meta = demo_file
    raw = path.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    _refused(tmp_path / "trunc.npz", "corrupted or truncated")
    (tmp_path / "empty.npz").write_bytes(b"")
    _refused(tmp_path / "empty.npz")
    (tmp_path / "text.npz").write_text("hello, not a zip\n")
    _refused(tmp_path / "text.npz", "corrupted or truncated")
    _refused(_zip(tmp_path / "foreign.npz", {"readme.txt": b"hi"}), "not an .npy array")
    np.savez(tmp_path / "plain.npz", depths=arrays["depths"])
    _refused(tmp_path / "plain.npz", "no header")
    _refused(_zip(tmp_path / "list.npz", {"__arj_header__.npy": _npy(np.frombuffer(b"[1, 2]", np.uint8))}),
             "header is a JSON list")
    _refused(_zip(tmp_path / "notjson.npz", {"__arj_header__.npy": _npy(np.frombuffer(b"{nope", np.uint8))}),
             "not valid JSON")
    save_arrays(tmp_path / "other.npz", arrays, fmt="arj.renderer", version=1, metadata=meta)
    _refused(tmp_path / "other.npz", "format 'arj.renderer'", "'arj.demo'")
    save_arrays(tmp_path / "v3.npz", arrays, fmt=DEMO_FORMAT, version=3, metadata=meta)   # v2 is multi-step
    _refused(tmp_path / "v3.npz", "version 3")
    (tmp_path / "folder.npz").mkdir()
    _refused(tmp_path / "folder.npz", "folder")
    with pytest.raises(FileNotFoundError):
        load_demo(tmp_path / "missing.npz")


def test_flipped_data_byte_fails_the_checksum(tmp_path, demo_file):
    path, arrays, _ = demo_file
    raw = bytearray(path.read_bytes())
    needle = arrays["h_demo"].tobytes()
    i = raw.find(needle)
    assert i > 0
    raw[i + needle.rfind(b"\x00")] ^= 0x01   # one zero byte of the heightmap's data
    (tmp_path / "flip.npz").write_bytes(bytes(raw))
    _refused(tmp_path / "flip.npz")


def test_pickled_member_is_refused_and_never_run(tmp_path):
    sentinel = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (Path.touch, (sentinel,))

    obj = np.array([Evil()], dtype=object)
    any_arrays = lambda p: load_arrays(p, fmt="x", version=1)  # noqa: E731 - no schema: any plain arrays
    members = {"__arj_header__.npy": _header({}, "x", 1, blob=("object", [1])), "blob.npy": _npy(obj)}
    _refused(_zip(tmp_path / "pickle.npz", members), "'blob'", "plain bool, integer or float", loader=any_arrays)
    members["__arj_header__.npy"] = _header({}, "x", 1, blob=("float32", [1]))
    _refused(_zip(tmp_path / "pickle2.npz", members), "'blob'", "stored as object", loader=any_arrays)
    assert not sentinel.exists()


# ------------------------------------------------------------------------------- 4. memory safety


def _bounded(fn, max_s=2.0, max_mb=64):
    """Run ``fn`` (which must raise FileFormatError); assert it took < max_s and < max_mb of Python/NumPy
    allocations. Returns the message."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(FileFormatError) as e:
            fn()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    dt = time.perf_counter() - t0
    assert dt < max_s, f"took {dt:.2f} s"
    assert peak < max_mb << 20, f"peak allocation {peak / 2**20:.0f} MiB"
    return str(e.value)


def test_huge_declared_shapes_are_refused_before_inflating(tmp_path, demo_file):
    _, arrays, meta = demo_file
    zeros = b"\x00" * (1 << 20)   # deflates to ~1 kB: a naive loader would allocate the declared size
    huge = (10_000, 16_384, 16_384)  # 10 TB of float32
    # (a) the member's own .npy header claims 10 TB while the JSON header declares the real shape
    members = {"__arj_header__.npy": _header(arrays, metadata=meta),
               **{f"{k}.npy": _npy(v) for k, v in arrays.items()},
               "depths.npy": _npy_claiming("<f4", huge, zeros)}
    p = _zip(tmp_path / "bomb_a.npz", members, zipfile.ZIP_DEFLATED)
    assert p.stat().st_size < 100_000
    msg = _bounded(lambda: load_demo(p))
    assert "'depths' is stored as float32[10000, 16384, 16384]" in msg and "declares float32[2, 12, 16]" in msg
    # (b) both headers claim it, consistently across arrays: refused from the JSON header alone, by the
    # format's dimension bounds (N <= 10000 frames) and by the size cap (all arrays together <= 4 GiB)
    members["__arj_header__.npy"] = _header(arrays, metadata=meta, depths=("float32", (10 ** 6, 12, 16)),
                                            T_world_cam=("float32", (10 ** 6, 4, 4)))
    p = _zip(tmp_path / "bomb_b.npz", members, zipfile.ZIP_DEFLATED)
    assert "N = 1000000, expected 1 <= N <= 10000" in _bounded(lambda: load_demo(p))
    members["__arj_header__.npy"] = _header(arrays, metadata=meta, depths=("float32", huge),
                                            T_world_cam=("float32", (huge[0], 4, 4)))
    p = _zip(tmp_path / "bomb_c.npz", members, zipfile.ZIP_DEFLATED)
    msg = _bounded(lambda: load_demo(p))
    assert f"more than the {4 << 30} allowed" in msg, msg
    # ... and for any arj file by the size cap (all arrays together), which the caller can lower or raise
    generic = {"__arj_header__.npy": _header({}, fmt="x", version=1, blob=("float32", [1 << 40])),
               "blob.npy": _npy_claiming("<f4", (1 << 40,), zeros)}
    p = _zip(tmp_path / "bomb_d.npz", generic, zipfile.ZIP_DEFLATED)
    msg = _bounded(lambda: load_arrays(p, fmt="x", version=1))
    assert f"declare {4 << 40} bytes, more than the {4 << 30} allowed" in msg
    # (c) declared and stored shapes agree but the member holds less data than they need
    generic = {"__arj_header__.npy": _header({}, fmt="x", version=1, blob=("float32", [1 << 26])),
               "blob.npy": _npy_claiming("<f4", (1 << 26,), zeros)}
    p = _zip(tmp_path / "bomb_e.npz", generic, zipfile.ZIP_DEFLATED)
    assert "needs 268435456" in _bounded(lambda: load_arrays(p, fmt="x", version=1))


def test_size_cap_is_adjustable(tmp_path):
    p = save_arrays(tmp_path / "a.npz", {"a": np.zeros(1000, np.float64)}, fmt="x", version=1)
    with pytest.raises(FileFormatError, match="declare 8000 bytes, more than the 4000 allowed"):
        load_arrays(p, fmt="x", version=1, max_bytes=4000)
    arrays, _ = load_arrays(p, fmt="x", version=1, max_bytes=8000)
    assert arrays["a"].shape == (1000,)


def test_bounded_checker_itself_rejects_a_big_allocation_or_a_silent_load():
    def greedy():
        blob = np.ones(128 << 20, np.uint8)   # 128 MiB, traced by tracemalloc
        raise FileFormatError(f"x ({blob[0]})")

    with pytest.raises(AssertionError, match="peak allocation"):
        _bounded(greedy)
    with pytest.raises(pytest.fail.Exception):
        _bounded(lambda: None)   # a loader that accepts is not "refused"


# ------------------------------------------------------------------------------- 5. non-finite geometry


def test_fuse_heightmap_rejects_nonfinite_poses_and_intrinsics():
    depths, T = _scan()
    ok = fuse_heightmap(depths, K, T, SPEC)
    bad = T.copy()
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match=r"T_world_cam\[1\] holds NaN.*finite camera-to-world poses"):
        fuse_heightmap(depths, K, bad, SPEC)
    bad[1, 0, 3] = np.inf
    with pytest.raises(ValueError, match=r"T_world_cam\[1\] holds inf"):
        fuse_heightmap(depths, K, bad, SPEC)
    for field, v, msg in (("cx", np.nan, "intrinsics.cx=nan: expected a finite"),
                          ("cy", np.inf, "intrinsics.cy=inf: expected a finite"),
                          ("fx", -20.0, "intrinsics.fx=-20.0: expected a positive focal length"),
                          ("fy", np.nan, "intrinsics.fy=nan"),
                          ("width", 0, "intrinsics.width=0")):
        with pytest.raises(ValueError, match=msg):
            fuse_heightmap(depths, K._replace(**{field: v}), T, SPEC)
    with pytest.raises(ValueError, match=r"gripper_box\[0\] holds NaN"):
        fuse_heightmap(depths, K, T, SPEC, gripper_box=np.array([[np.nan, 0, 0], [1, 1, 1]], np.float32))
    assert int(ok.seen.sum()) > 0


def test_fuse_heightmap_under_jit_drops_a_nonfinite_frame():
    """Traced poses cannot raise: a frame with a NaN pose contributes no points (no fake cells in column 0)."""
    depths, T = _scan()
    depths[1, 6:, :] = 0.45   # frame 1 differs from frame 0, so dropping it is visible
    bad = T.copy()
    bad[1, 0, 3] = np.nan
    fused = jax.jit(lambda t: fuse_heightmap(depths, K, t, SPEC))(bad)
    only0 = fuse_heightmap(depths[:1], K, T[:1], SPEC)
    both = fuse_heightmap(depths, K, T, SPEC)
    np.testing.assert_array_equal(np.asarray(fused.height), np.asarray(only0.height))
    np.testing.assert_array_equal(np.asarray(fused.seen), np.asarray(only0.seen))
    assert not np.array_equal(np.asarray(both.height), np.asarray(only0.height))  # frame 1 does matter


# ------------------------------------------------------------------------------- 1. demo semantics


@pytest.fixture(scope="module")
def scene():
    import arj.sim as sim

    return sim.make_scene("mug", gripper=sim.GripperConfig(width=48, height=27))


def test_demo_at_another_control_period_is_refused(scene, demo_file):
    from arj.imitation.live import check_demo_period

    d = load_demo(demo_file[0])
    dt = float(scene.info.gripper.config.control_dt)
    check_demo_period(scene, d._replace(control_dt=dt))   # the same period passes
    for other in (2 * dt, dt / 2, dt * (1 + 1e-4)):
        with pytest.raises(ValueError, match=r"demo.control_dt=.* differs from the scene's control period.*"
                                             r"does not resample"):
            check_demo_period(scene, d._replace(control_dt=other))


def test_scan_poses_must_be_finite(scene):
    from arj.sim.scan import render_views

    T = np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))
    T[2, 1, 3] = np.nan
    with pytest.raises(ValueError, match=r"T_world_ee\[2\] holds NaN"):
        render_views(scene, scene.data0, T)


# ------------------------------------------------------------------------------- 9. configs and the CLI


def test_config_key_type_and_size_errors(tmp_path):
    (tmp_path / "unknown.toml").write_text("[train]\nlr = 0.1\nlearning_rate = 0.2\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) train.learning_rate; valid keys: train.optimizer"):
        load_config(Uq1dConfig, tmp_path / "unknown.toml")
    with pytest.raises(ConfigError, match="train.epochs: expected an integer, got str 'many'"):
        load_config(Uq1dConfig, overrides=["train.epochs=many"])
    with pytest.raises(ConfigError, match="train.lr: expected a number, got bool"):
        load_config(Uq1dConfig, overrides=["train.lr=true"])
    with pytest.raises(ConfigError, match="seeds: 100000000000000000000 is too large, expected an integer within 64"):
        load_config(Uq1dConfig, overrides=["seeds=100000000000000000000"])
    with pytest.raises(ConfigError, match="train.lr: .* is too large, expected a finite number"):
        load_config(Uq1dConfig, overrides=[f"train.lr={10 ** 400}"])
    with pytest.raises(ConfigError, match="train.lr: -1.0 is out of range, expected > 0"):
        load_config(Uq1dConfig, overrides=["train.lr=-1.0"])
    (tmp_path / "binary.toml").write_bytes(b"seeds = 3\n\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match=r"binary.toml: not a UTF-8 text file.*byte 10 is 0xff"):
        load_config(Uq1dConfig, tmp_path / "binary.toml")
    with open(tmp_path / "big.toml", "wb") as f:
        f.truncate((16 << 20) + 1)
    with pytest.raises(ConfigError, match="big.toml: larger than 16777216 bytes"):
        read_toml(tmp_path / "big.toml")
    with pytest.raises(ConfigError, match="is a folder, expected a TOML file"):
        load_config(Uq1dConfig, tmp_path)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(Uq1dConfig, tmp_path / "missing.toml")


def test_inline_table_override_merges(tmp_path):
    assert apply_overrides({"train": {"lr": 1.0, "epochs": 2}}, ["train={lr=0.1}"]) == \
        {"train": {"lr": 0.1, "epochs": 2}}
    (tmp_path / "c.toml").write_text("[train]\nepochs = 7\n")
    cfg = load_config(Uq1dConfig, tmp_path / "c.toml", ["train={lr=0.5, batch_size=3}"])
    assert (cfg.train.lr, cfg.train.batch_size, cfg.train.epochs) == (0.5, 3, 7)
    assert cfg.train.optimizer == Uq1dConfig().train.optimizer
    with pytest.raises(ConfigError, match="train.nope"):
        load_config(Uq1dConfig, overrides=["train={nope=1}"])


@pytest.mark.parametrize("argv, needle", [
    (["run", "uq1d", "--config", "{tmp}"], "is a folder, expected a TOML file"),
    (["run", "uq1d", "--config", "{tmp}/binary.toml"], "not a UTF-8 text file"),
    (["run", "uq1d", "seeds=100000000000000000000"], "too large"),
    (["run", "uq1d", "--out", ""], "--out '': expected a folder name"),
    (["run", "uq1d", "--out", "{tmp}/full"], "already holds results.json; choose a new folder, or pass --force"),
    (["run", "uq1d", "--out", "{tmp}/file.txt"], "exists and is not a folder"),
    (["run", "uq1d", "--out", "{tmp}/file.txt/sub"], "cannot use this folder"),
    (["sweep", "{tmp}/file.txt"], "not valid TOML"),
])
def test_cli_user_errors_are_one_line_exit_2(tmp_path, capsys, argv, needle):
    (tmp_path / "binary.toml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "results.json").write_text('{"old": 1}\n')
    (tmp_path / "file.txt").write_text("x")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("arj: error: ") and "\n" not in err and "Traceback" not in err, err
    assert needle in err, err
    assert (tmp_path / "full" / "results.json").read_text() == '{"old": 1}\n'   # untouched
    assert sorted(p.name for p in (tmp_path / "full").iterdir()) == ["results.json"]


# ------------------------------------------------------------------------------- 8. results folders


def test_claim_out_dir_never_mixes_runs(tmp_path, capsys):
    out = tmp_path / "run"
    assert claim_out_dir(out) == out and out.is_dir()           # missing -> created
    assert claim_out_dir(out) == out                            # empty -> used as is
    (out / "results.json").write_text('{"old": 1}\n')
    with pytest.raises(OutDirError, match=r"run: already holds results.json; choose a new folder"):
        claim_out_dir(out)
    # --force: the earlier contents are moved aside, nothing is deleted
    assert claim_out_dir(out, force=True) == out and list(out.iterdir()) == []
    moved = [p for p in tmp_path.iterdir() if p.name.startswith("run.replaced-")]
    assert len(moved) == 1 and (moved[0] / "results.json").read_text() == '{"old": 1}\n'
    assert str(moved[0]) in capsys.readouterr().out
    # a default name takes the next free -2, -3, ...
    (out / "x").write_text("")
    assert claim_out_dir(out, unique=True) == tmp_path / "run-2"
    (tmp_path / "run-2" / "x").write_text("")
    assert claim_out_dir(out, unique=True) == tmp_path / "run-3"
    with pytest.raises(OutDirError, match="--out '': expected a folder name"):
        claim_out_dir("")
    cwd = os.getcwd()
    try:
        os.chdir(out)
        with pytest.raises(OutDirError, match="is the current folder"):
            claim_out_dir(".", force=True)
    finally:
        os.chdir(cwd)
    assert (out / "x").exists()


def test_prepare_out_dir_never_overwrites_results(tmp_path):
    out = tmp_path / "o"
    prepare_out_dir(Uq1dConfig(), out)
    assert (out / "config.toml").is_file()
    (out / "results.json").write_text('{"old": 1}\n')
    before = (out / "config.toml").read_bytes()
    with pytest.raises(OutDirError, match="already holds results.json of an earlier run"):
        prepare_out_dir(Uq1dConfig(seeds=2), out)
    assert (out / "config.toml").read_bytes() == before and (out / "results.json").read_text() == '{"old": 1}\n'


def test_new_result_files_follow_the_umask(tmp_path):
    p = atomic_write_json(tmp_path / "r.json", {"a": 1})
    umask = os.umask(0o022)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask


# ------------------------------------------------------------------------------- 7. the sweep store


def test_torn_last_line_is_repaired_and_records_kept(tmp_path):
    p = tmp_path / "results.jsonl"
    good = [{"run_id": "a", "point": {}, "seed": 0, "metrics": {"m": 1.0}},
            {"run_id": "b", "point": {}, "seed": 1, "metrics": {"m": 2.0}}]
    torn = b'{"run_id": "c", "point": {}, "se'
    p.write_bytes(b"".join(json.dumps(r).encode() + b"\n" for r in good) + torn)
    assert read_jsonl(p) == good and sweep.read_results(p) == good    # read: the torn line is ignored
    assert repair_jsonl(p) == torn                                     # repair: set aside, not deleted
    assert (tmp_path / "results.jsonl.torn").read_bytes() == torn + b"\n"
    assert read_jsonl(p) == good and p.read_bytes().endswith(b"}\n")
    assert repair_jsonl(p) == b""                                      # idempotent
    p.write_bytes(p.read_bytes() + torn)                               # a killed writer again
    append_jsonl(p, {"run_id": "c", "point": {}, "seed": 2, "metrics": {"m": 3.0}})
    assert [r["run_id"] for r in sweep.read_results(p)] == ["a", "b", "c"]
    p.write_bytes(p.read_bytes()[:-1])                                 # last record without its newline
    assert repair_jsonl(p) == b"" and p.read_bytes().endswith(b"}\n") and len(read_jsonl(p)) == 3


@pytest.mark.parametrize("line, needle", [
    (b"[1, 2]", "line 2 is a JSON list, expected an object"),
    (b"{not json", "line 2 is not valid JSON"),
    (b'{"run_id": "x", "point": {}, "seed": -1, "metrics": {}}', "line 2: record.seed = -1 is out of range"),
    (b'{"point": {}, "seed": 0, "metrics": {}}', "line 2: record.run_id is missing"),
])
def test_bad_middle_line_is_refused_naming_it(tmp_path, line, needle):
    p = tmp_path / "results.jsonl"
    rec = json.dumps({"run_id": "a", "point": {}, "seed": 0, "metrics": {}}).encode()
    p.write_bytes(rec + b"\n" + line + b"\n" + rec + b"\n")
    before = p.read_bytes()
    with pytest.raises(FileFormatError, match=f"{p}: {needle}"):
        sweep.read_results(p)
    with pytest.raises(FileFormatError, match="line 2"):
        repair_jsonl(p, sweep.RESULT_RECORD)
    assert p.read_bytes() == before                                    # nothing rewritten


def _uq1d_spec(tmp_path, body):
    p = tmp_path / "s.toml"
    p.write_text('study = "uq1d"\nmetric = "m"\n' + body)
    return p


def test_summary_survives_a_torn_line_and_names_a_bad_one(tmp_path, capsys):
    spec_path = _uq1d_spec(tmp_path, '[grid]\n"train.lr" = [0.01, 0.02]\n')
    runs = sweep.expand_runs(sweep.load_spec(spec_path))
    out = tmp_path / "out"
    out.mkdir()
    lines = [json.dumps({"run_id": r.run_id, "point": r.point, "seed": r.seed, "sweep": "s", "study": "uq1d",
                         "metrics": {"m": float(i)}}) for i, r in enumerate(runs)]
    (out / "results.jsonl").write_text("\n".join(lines) + "\n" + lines[0][:20])
    rows = sweep.print_summary(spec_path, out_dir=out, plot=False, stream=io.StringIO())
    assert [r["mean"] for r in rows] == [0.0, 1.0]
    (out / "results.jsonl").write_text(lines[0] + "\n[]\n" + lines[1] + "\n")
    assert cli.main(["sweep", str(spec_path), "--out", str(out), "--summary"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("arj: error: ") and "line 2 is a JSON list" in err and "\n" not in err


@pytest.mark.parametrize("body, needle", [
    ('[random]\nsamples = 1000000000\n[random.axes]\n"train.lr" = { uniform = [0.001, 0.1] }\n',
     "the sweep has 1000000000 runs"),
    ("seeds = 100000000000000000000\n", "expected a count in 1..100000"),
    ('base = "sub"\n', "is a folder, expected a TOML file"),
])
def test_huge_or_odd_sweeps_are_refused_before_starting(tmp_path, body, needle):
    (tmp_path / "sub").mkdir()
    with pytest.raises(ConfigError, match=needle):
        sweep.load_spec(_uq1d_spec(tmp_path, body))


# ------------------------------------------------------------------------------- 3. renderer checkpoints


@pytest.fixture(scope="module")
def renderer_file(tmp_path_factory):
    from arj.explore.renderer import RendererConfig, init_renderer, save_renderer

    cfg = RendererConfig(widths=(4, 8), groups=2, convs_per_level=1)
    r = init_renderer(jax.random.PRNGKey(0), (8, 8), cfg, 0.2)
    return save_renderer(tmp_path_factory.mktemp("renderer") / "renderer.npz", r), cfg


def test_renderer_checkpoint_header_is_checked_before_building(tmp_path, renderer_file):
    from arj.explore.renderer import RENDERER_FORMAT, RENDERER_VERSION, RendererConfig, load_renderer

    path, cfg = renderer_file
    r = load_renderer(path, cfg, (8, 8), 1)
    assert r.shape == (8, 8) and r.cfg.arch() == cfg.arch()
    arrays, meta = load_arrays(path, fmt=RENDERER_FORMAT, version=RENDERER_VERSION)

    def edited(name, **changes):
        m = json.loads(json.dumps(meta))
        for k, v in changes.items():
            node = m
            *head, last = k.split(".")
            for h in head:
                node = node[h]
            node[last] = v
        return save_arrays(tmp_path / name, arrays, fmt=RENDERER_FORMAT, version=RENDERER_VERSION, metadata=m)

    _refused(edited("g0.npz", **{"cfg.groups": 0, "arch.groups": 0}), "metadata.cfg.groups = 0 is out of range",
             loader=load_renderer)
    _refused(edited("g3.npz", **{"cfg.groups": 3, "arch.groups": 3}), "invalid cfg", "must divide every width",
             loader=load_renderer)
    _refused(edited("arch.npz", **{"arch.groups": 4}), "disagrees with its cfg", loader=load_renderer)
    _refused(edited("shape.npz", shape=[8]), "metadata.shape", loader=load_renderer)
    _refused(edited("side.npz", shape=[8, 10 ** 9]), "metadata.shape[1]", loader=load_renderer)
    _refused(edited("z.npz", z_scale=-1.0), "metadata.z_scale", loader=load_renderer)
    _refused(edited("f.npz", factor=0), "factor 0 is not a positive integer", loader=load_renderer)
    _refused(edited("w.npz", **{"cfg.widths": [4, 8, 16], "arch.widths": [4, 8, 16]}),
             "the leaf names do not match", loader=load_renderer)
    other = RendererConfig(widths=(4, 16), groups=2, convs_per_level=1)
    _refused(path, "does not match the expected", loader=lambda p: load_renderer(p, other))
    _refused(path, "renderer grid", loader=lambda p: load_renderer(p, cfg, (16, 16)))


# ------------------------------------------------------------------------------- properties


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(x.dtype == y.dtype and x.shape == y.shape and
                                        np.array_equal(x, y, equal_nan=True) for x, y in
                                        ((np.asarray(a[k]), np.asarray(b[k])) for k in a))


_FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@_FAST
@given(data=st.data())
def test_random_byte_corruption_gives_fileformaterror_or_the_exact_demo(tmp_path, demo_file, data):
    path, arrays, meta = demo_file
    raw = bytearray(path.read_bytes())
    kind = data.draw(st.sampled_from(["truncate", "flip", "both"]))
    if kind in ("flip", "both"):
        for i in data.draw(st.lists(st.integers(0, len(raw) - 1), min_size=1, max_size=8)):
            raw[i] ^= data.draw(st.integers(1, 255))
    if kind in ("truncate", "both"):
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    p = tmp_path / "corrupt.npz"
    p.write_bytes(bytes(raw))
    try:
        d = load_demo(p)
    except FileFormatError as e:
        assert str(p) in str(e)
        return
    got, got_meta = load_arrays(p, fmt=DEMO_FORMAT, version=DEMO_VERSION)   # loaded: then exactly as written
    assert _same(got, arrays) and got_meta == meta and d.control_dt == meta["control_dt"]


_TREE = {"w": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.ones(4, np.float32),
         "layers": [{"k": np.full((2, 2), 0.5, np.float32)}], "step": np.int32(7)}


def _mutate(a: np.ndarray, how: str) -> np.ndarray:
    if how == "dtype":
        return a.astype(np.float64 if a.dtype != np.float64 else np.float32)
    if how == "lead":
        return a[None]
    if how == "drop":
        return a.reshape(-1)[1:] if a.size > 1 else a.reshape(1, 1)
    if how in ("nan", "inf", "-1e30"):
        b = np.array(a, copy=True).reshape(-1)
        b[0] = float(how) if b.dtype.kind == "f" else -(2 ** 31)
        return b.reshape(a.shape)
    raise AssertionError(how)


@_FAST
@given(data=st.data())
def test_random_array_and_header_edits_of_a_pytree(tmp_path, data):
    """dtype / shape / value changes of a leaf, or a header edit, in an otherwise well-formed file of the right
    format: ``load_pytree`` answers FileFormatError or exactly the template's structure and the stored values."""
    from arj.io import _flatten_named  # the leaf names save_pytree uses

    names, leaves, _ = _flatten_named(_TREE)
    arrays = {n: np.asarray(v) for n, v in zip(names, leaves)}
    meta = {"leaf_names": names, "note": "x"}
    edit = data.draw(st.sampled_from(["array", "header"]))
    fmt, version = "t.tree", 1
    if edit == "array":
        name = data.draw(st.sampled_from(names))
        arrays[name] = _mutate(arrays[name], data.draw(st.sampled_from(["dtype", "lead", "drop", "nan", "inf",
                                                                        "-1e30"])))
    else:
        which = data.draw(st.sampled_from(["format", "version", "metadata", "rename"]))
        if which == "format":
            fmt = data.draw(st.sampled_from(["t.other", "", "T.TREE"]))
        elif which == "version":
            version = data.draw(st.sampled_from([0, 2, -1, 2 ** 40]))
        elif which == "metadata":
            meta["note"] = data.draw(st.one_of(st.none(), st.integers(), st.floats(), st.text(max_size=5)))
        else:
            arrays["[9]"] = arrays.pop(data.draw(st.sampled_from(names)))
    p = save_arrays(tmp_path / "tree.npz", arrays, fmt=fmt, version=version, metadata=meta)
    template = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), _TREE)
    try:
        tree, _ = load_pytree(p, template, fmt="t.tree", version=1)
    except FileFormatError as e:
        assert str(p) in str(e)
        return
    got = dict(zip(names, _flatten_named(tree)[1]))
    assert _same(got, arrays)
    for n, leaf in zip(names, _flatten_named(template)[1]):
        assert got[n].dtype == leaf.dtype and got[n].shape == leaf.shape
    assert all(np.isfinite(v).all() for v in got.values() if v.dtype.kind == "f")


@_FAST
@given(cut=st.integers(0, 10_000), flips=st.lists(st.tuples(st.integers(0, 10 ** 6), st.integers(1, 255)),
                                                  max_size=4))
def test_random_corruption_of_a_pytree_file(tmp_path, cut, flips):
    p = save_pytree(tmp_path / "t.npz", _TREE, fmt="t.tree", version=1)
    raw = bytearray(p.read_bytes())
    for i, x in flips:
        raw[i % len(raw)] ^= x
    raw = raw[: len(raw) - cut % len(raw)] if cut else raw
    q = tmp_path / "c.npz"
    q.write_bytes(bytes(raw))
    try:
        tree, _ = load_pytree(q, _TREE, fmt="t.tree", version=1)
    except FileFormatError as e:
        assert str(q) in str(e)
        return
    assert _same(_leaf_dict(tree), _leaf_dict(_TREE))


def _leaf_dict(tree) -> dict:
    from arj.io import _flatten_named  # the leaf names save_pytree uses

    names, leaves, _ = _flatten_named(tree)
    return {n: np.asarray(v) for n, v in zip(names, leaves)}


def test_property_checker_rejects_a_silent_change(tmp_path):
    """``_same`` (the properties' notion of a correct load) tells a cast or a changed value from the original."""
    a = {"x": np.zeros(3, np.float32)}
    assert _same(a, {"x": np.zeros(3, np.float32)})
    assert not _same(a, {"x": np.zeros(3, np.float64)})
    assert not _same(a, {"x": np.array([0, 0, 1], np.float32)})
    assert not _same(a, {"x": np.zeros((1, 3), np.float32)})


_RECORDS = [{"run_id": f"r{i}", "point": {"train.lr": 0.01 * (i + 1)}, "seed": i, "metrics": {"m": i / 3}}
            for i in range(4)]


@_FAST
@given(cut=st.integers(0, sum(len(json.dumps(r)) + 1 for r in _RECORDS)))
def test_a_store_cut_anywhere_keeps_every_whole_record(tmp_path, cut):
    """A results store cut at any byte (a killed writer): reading gives exactly the records written in full,
    repairing sets the rest aside, and a resumed append lands after them."""
    text = b"".join(json.dumps(r).encode() + b"\n" for r in _RECORDS)
    p = tmp_path / "results.jsonl"
    p.write_bytes(text[:cut])
    ends = np.cumsum([len(json.dumps(r)) + 1 for r in _RECORDS]) - 1   # offset just after each record's "}"
    whole = [r for r, e in zip(_RECORDS, ends) if e <= cut]
    assert sweep.read_results(p) == whole
    kept = b"".join(json.dumps(r).encode() + b"\n" for r in whole)
    assert repair_jsonl(p, sweep.RESULT_RECORD) == text[len(kept):cut]   # the partial record, set aside
    assert p.read_bytes() == kept and sweep.read_results(p) == whole
    new = {"run_id": "new", "point": {}, "seed": 0, "metrics": {}}
    append_jsonl(p, new)
    assert sweep.read_results(p) == whole + [new]
    (tmp_path / "results.jsonl.torn").unlink(missing_ok=True)


def test_render_depth_refuses_non_finite_poses_and_principal_points():
    """A NaN camera pose or principal point used to render an all-miss image without a word (issue 18, class 5)."""
    import mujoco
    from mujoco import mjx

    from arj.geometry import Intrinsics
    from arj.sim.camera import render_depth

    m = mujoco.MjModel.from_xml_string('<mujoco><asset><material name="m"/></asset><worldbody><geom type="box" '
                                       'size=".1 .1 .1" material="m"/></worldbody></mujoco>')
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    model, data = mjx.put_model(m), mjx.put_data(m, d)
    intr = Intrinsics(20.0, 20.0, 7.5, 5.5, 16, 12)
    T = np.eye(4, dtype=np.float32)[None]
    T[0, :3, :3] = np.diag([1.0, -1.0, -1.0])
    T[0, 2, 3] = 0.5
    ok = render_depth(model, data, T, intr)
    assert float(np.asarray(ok.depth).max()) > 0                        # the checker's baseline: a hit
    bad = T.copy()
    bad[0, 0, 3] = np.nan
    with pytest.raises(ValueError, match=r"T_world_cam\[0\] holds NaN"):
        render_depth(model, data, bad, intr)
    with pytest.raises(ValueError, match="intrinsics.cx"):
        render_depth(model, data, T, intr._replace(cx=float("nan")))
