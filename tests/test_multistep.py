"""Multi-step tasks (issue 23, docs/multistep.md): the demo format v2 and its v1 reader, independent placement of
several objects, and one tiny end-to-end run of ``arj run multistep`` (2 scenes, 128 x 72 camera, 4 mm cells)
whose results the other tests read: the step alignments pick their own object, the masks hold it, the baseline
and the study's files."""
import json
import types

import jax
import numpy as np
import pytest

from arj import sim
from arj.config import ConfigError, load_config
from arj.geometry import HeightmapSpec, d435
from arj.imitation.demo import (DEMO_FORMAT, DEMO_VERSION_SEGMENTS, load_demo, make_demo, make_segment_demo,
                                save_demo, segment_demo)
from arj.io import FileFormatError, load_arrays, save_arrays
from arj.sim import multi

SPEC = HeightmapSpec.square(0.2, pixel_size=0.004)
INTR = d435(32, 18)


def _frames(box_xy=(0.0, 0.0), n=2):
    """n synthetic top-down frames from 0.4 m: the table at 0.4 m depth, a 4 cm block 5 cm tall under the
    camera's centre region (depth 0.35 m) when ``box_xy`` is the camera's position."""
    depths = np.full((n, INTR.height, INTR.width), 0.4, np.float32)
    depths[:, 7:11, 13:19] = 0.35
    T = np.tile(np.diag([1.0, -1.0, -1.0, 1.0]).astype(np.float32), (n, 1, 1))
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = box_xy[0], box_xy[1], 0.4
    return depths, T


def _v2_demo():
    d1, T1 = _frames((0.0, 0.0))
    d2, T2 = _frames((0.05, -0.03), n=3)
    X = np.eye(4, dtype=np.float32)
    X[:3, :3] = np.diag([1.0, -1.0, -1.0])
    X[2, 3] = 0.5
    actions = np.zeros((30, 7), np.float32)
    actions[12:18, 6] = 1.0
    segs = []
    for k, (d, T, b, n) in enumerate(((d1, T1, 0, 10), (d2, T2, 14, 16))):
        h = np.asarray(make_demo("x", d, T, INTR, SPEC, X, actions, 0.05).h_demo)
        segs.append({"object": ("mug", "coaster")[k], "depths": d, "T_world_cam": T, "X_start": X, "begin": b,
                     "steps": n, "mask": h > 0.005})
    return make_segment_demo("mug_coaster", segs, INTR, SPEC, actions, 0.05)


def test_demo_v2_round_trip_and_v1_still_loads(tmp_path):
    d, T = _frames()
    X = np.eye(4, dtype=np.float32)
    v1 = make_demo("reach", d, T, INTR, SPEC, X, np.zeros((5, 7), np.float32), 0.05)
    p1 = save_demo(tmp_path / "v1.npz", v1)
    _, meta = load_arrays(p1, fmt=DEMO_FORMAT, version=1)              # a demo without segments is still v1
    back = load_demo(p1)
    assert back.segments == () and np.array_equal(back.h_demo, v1.h_demo) and back.task == "reach"
    demo = _v2_demo()
    p2 = save_demo(tmp_path / "v2.npz", demo)
    load_arrays(p2, fmt=DEMO_FORMAT, version=DEMO_VERSION_SEGMENTS)
    got = load_demo(p2)
    assert [s.object for s in got.segments] == ["mug", "coaster"]
    for a, b in zip(demo.segments, got.segments):
        assert (a.begin, a.steps, a.v_demo) == (b.begin, b.steps, b.v_demo)
        for f in ("depths", "T_world_cam", "h_demo", "seen", "X_start", "mask"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    one = segment_demo(got, 1)
    assert one.segments == () and one.actions.shape == (16, 7) and one.depths.shape[0] == 3
    np.testing.assert_array_equal(one.actions, got.actions[14:30])
    assert not np.array_equal(got.segments[0].h_demo, got.segments[1].h_demo)   # each step its own map
    with pytest.raises(ValueError, match="no segments"):
        segment_demo(back, 0)
    with pytest.raises(ValueError, match="k=2"):
        segment_demo(got, 2)


def test_bad_v2_files_are_refused_naming_the_file(tmp_path):
    demo = _v2_demo()
    path = save_demo(tmp_path / "ok.npz", demo)
    arrays, meta = load_arrays(path, fmt=DEMO_FORMAT, version=DEMO_VERSION_SEGMENTS)
    bad = dict(arrays, seg_begin=np.array([0, 5], np.int64))           # step 1 overlaps step 0
    p = save_arrays(tmp_path / "overlap.npz", bad, fmt=DEMO_FORMAT, version=2, metadata=meta)
    with pytest.raises(FileFormatError, match=r"overlap\.npz.*segment 1 spans"):
        load_demo(p)
    p = save_arrays(tmp_path / "names.npz", arrays, fmt=DEMO_FORMAT, version=2,
                    metadata=dict(meta, segment_objects=["mug"]))
    with pytest.raises(FileFormatError, match=r"names\.npz.*segment_objects"):
        load_demo(p)
    v1_arrays = {k: v for k, v in arrays.items() if not k.startswith(("seg_", "later_"))}
    p = save_arrays(tmp_path / "v2_without_segments.npz", v1_arrays, fmt=DEMO_FORMAT, version=2, metadata=meta)
    with pytest.raises(FileFormatError, match=r"v2_without_segments\.npz.*missing"):
        load_demo(p)
    raw = bytearray(path.read_bytes())
    i = raw.find(arrays["later_h_demo"].tobytes()[:64])
    raw[i + 40] ^= 0xFF
    (tmp_path / "flipped.npz").write_bytes(bytes(raw))
    with pytest.raises(FileFormatError, match=r"flipped\.npz: (corrupted|checksum)"):
        load_demo(tmp_path / "flipped.npz")
    (tmp_path / "trunc.npz").write_bytes(path.read_bytes()[:2000])
    with pytest.raises(FileFormatError, match=r"trunc\.npz"):
        load_demo(tmp_path / "trunc.npz")


def test_objects_are_placed_independently_without_overlap():
    # the placement needs the objects' footprints only: no model is compiled for it
    task = multi.MULTI_TASKS["mug_coaster"]
    ms = types.SimpleNamespace(task=task, views=tuple(types.SimpleNamespace(
        info=types.SimpleNamespace(object=sim.object_info(n))) for n in task.objects))
    poses, gap = multi.sample_multi_poses(jax.random.PRNGKey(0), 64, ms)
    poses, gap = np.asarray(poses), np.asarray(gap)
    assert poses.shape == (64, 2, 3) and gap.min() >= multi.MultiPlacementConfig().min_gap - 1e-6
    fp = np.asarray(multi.footprints(ms))
    g = np.asarray(sim.footprint_gap(poses[:, 0, :2], poses[:, 0, 2], fp[0, 2:], poses[:, 1, :2], poses[:, 1, 2],
                                     fp[1, 2:]))
    np.testing.assert_allclose(g, gap, atol=1e-5)
    rel = poses[:, 1] - poses[:, 0]             # the objects moved relative to each other, not together
    assert np.std(rel[:, 2]) > 0.3 and abs(np.corrcoef(poses[:, 0, 2], poses[:, 1, 2])[0, 1]) < 0.4
    with pytest.raises(ValueError, match="poses.shape"):
        multi.multi_live_data(ms, np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="task="):
        multi.make_multi_scene("stack")


TINY = ["tasks=['mug_coaster']", "scenes=2", "gripper.width=128", "gripper.height=72"]


@pytest.fixture(scope="session")
def tiny_study(tmp_path_factory):
    from arj.experiments import multistep

    cfg = load_config(multistep.MultistepConfig, None, TINY)
    out = tmp_path_factory.mktemp("multistep") / "out"
    res = multistep.run(cfg, out, progress=False)
    return cfg, out, res


def test_study_runs_end_to_end(tiny_study):
    cfg, out, res = tiny_study
    saved = json.loads((out / "results.json").read_text())
    t = saved["tasks"]["mug_coaster"]
    assert t["scenes"] == 2 and t["successes"] + t["failures"] + t["refused"] == 2
    b = t["baselines"]["single_alignment"]
    assert b["scenes"] == 2 and b["successes"] + b["failures"] + b["refused"] == 2
    assert (out / "alignment_mug_coaster.png").stat().st_size > 10_000
    assert (out / "table_multistep.txt").read_text().startswith("Task")
    demo = load_demo(out / "demo_mug_coaster.npz")
    assert [s.object for s in demo.segments] == ["mug", "coaster"] and demo.segments[1].begin > demo.segments[0].steps


def test_each_step_is_aligned_to_its_own_object(tiny_study):
    _, out, res = tiny_study
    t = res["tasks"]["mug_coaster"]
    for sc in t["per_scene"]:
        if sc["refused"]:
            continue
        # the error is against the step's OWN object's true motion: the mug, then the coaster
        assert max(sc["align_pos_err_mm"]) < 5.0 and max(sc["align_yaw_err_deg"]) < 2.0, sc
    assert sum(not s["refused"] for s in t["per_scene"]) >= 1
    # the masks hold the step's object: the mug's near the mug's demo pose, the coaster's near the coaster's
    demo = load_demo(out / "demo_mug_coaster.npz")
    from arj.geometry import cell_centers

    xc, yc = cell_centers(demo.spec, numpy=True)
    for sg, (x, y, _) in zip(demo.segments, multi.MULTI_TASKS["mug_coaster"].demo_poses):
        r, c = np.nonzero(sg.mask)
        assert np.hypot(xc[c].mean() - x, yc[r].mean() - y) < 0.03, (sg.object, xc[c].mean(), yc[r].mean())
    # before step 1 the mug is lifted (it hovers where it was): the map changed between the steps
    assert float(demo.segments[1].h_demo.max()) > float(demo.segments[0].h_demo.max()) + 0.05


def test_bad_study_config_is_refused():
    from arj.experiments import multistep

    with pytest.raises(ConfigError, match="live.search"):
        load_config(multistep.MultistepConfig, None, ["live.search=window"])
    with pytest.raises(ConfigError, match="tasks"):
        load_config(multistep.MultistepConfig, None, ["tasks=['stack']"])
