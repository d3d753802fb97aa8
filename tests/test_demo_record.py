"""The Demo record: fused on creation, validated, saved atomically and reloaded bit for bit."""
import numpy as np
import pytest

from arj.geometry import HeightmapSpec, d435, pose_from_xyzrpy
from arj.imitation.demo import load_demo, make_demo, save_demo
from arj.io import FileFormatError


def _box_depth(intr, cam_z=0.5, box_half=0.05, box_h=0.04):
    """z-depth of a camera looking straight down from cam_z at a box centred under it."""
    u = np.arange(intr.width)[None, :]
    v = np.arange(intr.height)[:, None]
    x_top = (u - intr.cx) / intr.fx * (cam_z - box_h)
    y_top = (v - intr.cy) / intr.fy * (cam_z - box_h)
    on_box = (np.abs(x_top) <= box_half) & (np.abs(y_top) <= box_half)
    return np.where(on_box, cam_z - box_h, cam_z).astype(np.float32)


def _demo():
    intr = d435(64, 36)
    spec = HeightmapSpec.square(0.3, 0.005)
    T = np.asarray(pose_from_xyzrpy(0.0, 0.0, 0.5, np.pi, 0.0, 0.0))[None]
    depth = _box_depth(intr)[None]
    actions = np.zeros((5, 7), np.float32)
    actions[:, 2] = -0.1
    actions[3:, 6] = 1.0
    return make_demo("reach", depth, T, intr, spec, np.asarray(T[0]), actions, 0.05)


def test_make_save_load_round_trip(tmp_path):
    demo = _demo()
    assert demo.v_demo > 0 and demo.h_demo.max() == pytest.approx(0.04, abs=1e-4)
    p = save_demo(tmp_path / "demo.npz", demo)
    back = load_demo(p)
    for name in ("depths", "T_world_cam", "h_demo", "seen", "X_demo_start", "actions", "gripper_box"):
        np.testing.assert_array_equal(getattr(back, name), getattr(demo, name))
    assert back.spec == demo.spec and back.intrinsics == demo.intrinsics and back.v_demo == demo.v_demo


def test_bad_actions_rejected():
    demo = _demo()
    with pytest.raises(ValueError, match="actions"):
        make_demo("reach", demo.depths, demo.T_world_cam, demo.intrinsics, demo.spec, demo.X_demo_start,
                  np.zeros((4, 6)), 0.05)
    bad = np.zeros((4, 7))
    bad[0, 6] = 2.0
    with pytest.raises(ValueError, match="gripper"):
        make_demo("reach", demo.depths, demo.T_world_cam, demo.intrinsics, demo.spec, demo.X_demo_start, bad, 0.05)


def test_empty_scan_rejected():
    demo = _demo()
    flat = np.full_like(demo.depths, 0.5)
    with pytest.raises(ValueError, match="no object"):
        make_demo("reach", flat, demo.T_world_cam, demo.intrinsics, demo.spec, demo.X_demo_start, demo.actions, 0.05)


def test_corrupted_and_truncated_files(tmp_path):
    p = save_demo(tmp_path / "demo.npz", _demo())
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) - 200])
    with pytest.raises(FileFormatError):
        load_demo(p)
    q = tmp_path / "other.npz"
    np.savez(q, depths=np.zeros((1, 2, 2)))
    with pytest.raises(FileFormatError, match="not an arj file"):
        load_demo(q)
