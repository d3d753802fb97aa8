"""Layer 0: configs (validation, overrides, round trip) and files (atomic, checksummed, pickle-free)."""
import dataclasses
import zipfile

import numpy as np
import pytest

from arj import config as C
from arj import io as aio


@dataclasses.dataclass(frozen=True)
class Model:
    members: int = C.field(5, ge=1)
    widths: tuple[int, ...] = C.field((50, 50), ge=1)
    activation: str = C.field("relu", choices=("relu", "tanh"))


@dataclasses.dataclass(frozen=True)
class Study:
    model: Model = dataclasses.field(default_factory=Model)
    lr: float = C.field(1e-2, gt=0)
    seeds: int = C.field(3, ge=1)
    plot: bool = True


def test_defaults_file_and_overrides(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text("lr = 0.5\n[model]\nmembers = 7\n")
    cfg = C.load_config(Study, f, ["model.widths=[10, 20, 30]", "plot=false"])
    assert cfg == Study(model=Model(members=7, widths=(10, 20, 30)), lr=0.5, plot=False)


@pytest.mark.parametrize("override, needle", [
    ("model.members=0", "model.members"), ("lr=-1", "lr"), ("model.bogus=1", "valid keys: model.members"),
    ("seeds=1.5", "seeds"), ("plot=3", "plot"), ("model.activation=gelu", "model.activation"),
    ("model.widths=[0]", "model.widths"), ("nokey", "key=value"),
])
def test_bad_values_name_the_field(override, needle):
    with pytest.raises(C.ConfigError, match=needle.replace(".", r"\.")):
        C.load_config(Study, None, [override])


def test_toml_round_trip(tmp_path):
    cfg = C.load_config(Study, None, ["model.members=2", "lr=3e-4"])
    p = C.save_config(cfg, tmp_path / "cfg.toml")
    assert C.load_config(Study, p) == cfg


def test_unknown_key_in_file(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text("learning_rate = 0.1\n")
    with pytest.raises(C.ConfigError, match="learning_rate"):
        C.load_config(Study, f)


def test_arrays_round_trip_and_corruption(tmp_path):
    p = tmp_path / "a.npz"
    arrs = {"x": np.arange(12.0).reshape(3, 4), "m": np.array([True, False])}
    aio.save_arrays(p, arrs, fmt="arj.test", version=1, metadata={"k": 3})
    out, meta = aio.load_arrays(p, fmt="arj.test", version=1)
    assert meta == {"k": 3}
    np.testing.assert_array_equal(out["x"], arrs["x"])
    with pytest.raises(aio.FileFormatError, match="version"):
        aio.load_arrays(p, fmt="arj.test", version=2)
    with pytest.raises(aio.FileFormatError, match="format"):
        aio.load_arrays(p, fmt="arj.other", version=1)
    # flip bytes inside the stored array: the checksum (or the zip CRC) must catch it
    raw = bytearray(p.read_bytes())
    with zipfile.ZipFile(p) as z:
        info = z.getinfo("x.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 128 + 8
    raw[start] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(aio.FileFormatError):
        aio.load_arrays(p, fmt="arj.test", version=1)
    p.write_bytes(bytes(raw[: len(raw) // 2]))
    with pytest.raises(aio.FileFormatError, match="corrupted or truncated"):
        aio.load_arrays(p, fmt="arj.test", version=1)


def test_object_arrays_refused(tmp_path):
    with pytest.raises(ValueError, match="dtype object"):
        aio.save_arrays(tmp_path / "o.npz", {"o": np.array([{}, 1], dtype=object)}, fmt="f", version=1)


def test_pytree_checkpoint_mismatch(tmp_path):
    tree = {"w": np.ones((2, 3), np.float32), "b": [np.zeros(3, np.float32)]}
    p = aio.save_pytree(tmp_path / "ck.npz", tree, fmt="arj.ckpt", version=1)
    back, _ = aio.load_pytree(p, tree, fmt="arj.ckpt", version=1)
    np.testing.assert_array_equal(back["w"], tree["w"])
    other = {"w": np.ones((2, 4), np.float32), "b": [np.zeros(3, np.float32)]}
    with pytest.raises(aio.FileFormatError, match="w"):
        aio.load_pytree(p, other, fmt="arj.ckpt", version=1)


def test_jsonl_torn_last_line(tmp_path):
    p = tmp_path / "r.jsonl"
    aio.append_jsonl(p, {"a": 1})
    aio.append_jsonl(p, {"a": 2})
    with open(p, "a") as f:
        f.write('{"a": 3')  # a writer killed mid-line
    assert aio.read_jsonl(p) == [{"a": 1}, {"a": 2}]


@dataclasses.dataclass(frozen=True)
class Pair:
    yaw_range_deg: tuple[float, float] = (-45.0, 45.0)


def test_fixed_length_tuple():
    assert C.load_config(Pair, None, ["yaw_range_deg=[-10, 20]"]).yaw_range_deg == (-10.0, 20.0)
    with pytest.raises(C.ConfigError, match="2 items"):
        C.load_config(Pair, None, ["yaw_range_deg=[1, 2, 3]"])
