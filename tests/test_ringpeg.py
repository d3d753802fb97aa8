"""arj.experiments.ringpeg: the rendered geometry agrees with the labels (peg centred at zero offset, shifts
move it the expected way), the OOD sets differ from ID as intended (hr changes the height, sor shows the
sphere, smor the distractors), the config files (and the thesis' parameter counts), and a small
end-to-end run writing results.json and the figures."""
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arj import config as cfglib
from arj.experiments import _ringpeg_data as D
from arj.experiments import ringpeg

ROOT = Path(__file__).resolve().parent.parent
SIZE = 32
CAM = (0.0, 0.0, -0.12)


@pytest.fixture(scope="module")
def scenes():
    return D.build_scenes(SIZE, 1, n_smor=3, distractor_seed=0, cam_offset=CAM)


def _orange(img):
    """bool[H, W]: pixels of the orange peg post (r dominant, then g, little b)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r > 0.25) & (r > g + 0.1) & (g > b + 0.05)


def _peg_or_base(img):
    """bool[H, W]: pixels that are neither table green nor ring blue (the peg post and its base plate)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    table = (g > r + 0.1) & (g > b + 0.1)
    ring = (b > r + 0.2) & (b > g + 0.2)
    return ~table & ~ring


def _centroid(mask):
    rows, cols = np.nonzero(mask)
    return rows.mean(), cols.mean()


def test_peg_is_centred_at_zero_offset_and_shifts_follow_the_labels(scenes):
    off = jnp.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.0, 0.03, 0.0], [-0.03, -0.02, 0.0]], jnp.float32)
    imgs = np.asarray(D.render_images(scenes.clean, D.gripper_poses(off, 0.15)))
    assert imgs.shape == (4, SIZE, SIZE, 3) and imgs.min() >= 0.0 and imgs.max() <= 1.0
    k = scenes.clean.info.intrinsics
    c = (SIZE - 1) / 2.0
    m0 = _orange(imgs[0])
    assert m0.sum() >= 4
    r0, c0 = _centroid(m0)
    assert abs(r0 - c) < 0.6 and abs(c0 - c) < 0.6
    assert np.mean(m0 == m0[:, ::-1]) > 0.97 and np.mean(m0 == m0[::-1, :]) > 0.97  # symmetric about the centre
    depth = 0.15 - CAM[2] - 0.09            # camera height above the peg top (post top at z = 0.09 m)
    lab = np.asarray(D.labels_from_offsets(off))
    np.testing.assert_allclose(lab, -np.asarray(off))
    for i in (1, 2, 3):
        r, cc = _centroid(_orange(imgs[i]))
        # label (peg - tcp) in world x -> image column +x; world y -> camera y = -world y -> image row down
        exp_col = c + k.fx * lab[i, 0] / depth
        exp_row = c - k.fy * lab[i, 1] / depth
        assert abs(cc - exp_col) < 0.2 * abs(k.fx * 0.03 / depth) + 0.6, (i, cc, exp_col)
        assert abs(r - exp_row) < 0.2 * abs(k.fy * 0.03 / depth) + 0.6, (i, r, exp_row)
    # a +3 cm gripper shift in x moves the peg LEFT in the image, +3 cm in y moves it DOWN
    assert _centroid(_orange(imgs[1]))[1] < c0 - 1 and _centroid(_orange(imgs[2]))[0] > r0 + 1


def test_yaw_turns_only_the_peg_in_the_image(scenes):
    off = jnp.array([[0.05, 0.0, math.radians(8)], [0.05, 0.0, -math.radians(8)], [0.05, 0.0, 0.0]], jnp.float32)
    imgs = np.asarray(D.render_images(scenes.clean, D.gripper_poses(off, 0.15)))
    for i in (0, 1):
        peg = _peg_or_base(imgs[i]) | _peg_or_base(imgs[2])
        rows, cols = np.nonzero(peg)
        changed = np.any(np.abs(imgs[i] - imgs[2]) > 1e-3, -1)
        assert changed.sum() >= 3                                   # the yaw is visible ...
        rr, cc = np.nonzero(changed)                                # ... on the peg and its base only
        assert rr.min() >= rows.min() - 1 and rr.max() <= rows.max() + 1
        assert cc.min() >= cols.min() - 1 and cc.max() <= cols.max() + 1
    assert np.any(np.abs(imgs[0] - imgs[1]) > 1e-3)                  # +8 and -8 deg differ


def test_hr_set_changes_height_and_keeps_labels(scenes):
    off, z, traj = D.hr_set(jax.random.key(1), 2, 5, 0.20, 0.11, 0.005, 1.0)
    assert off.shape == (10, 3) and np.allclose(np.asarray(z[:5]), np.linspace(0.20, 0.11, 5))
    lab = np.asarray(D.labels_from_offsets(off)).reshape(2, 5, 3)
    assert np.all(lab == lab[:, :1]) and np.all(np.asarray(traj) == np.repeat([0, 1], 5))
    imgs = np.asarray(D.render_images(scenes.clean, D.gripper_poses(off, z)))
    area = np.array([_orange(i).sum() for i in imgs]).reshape(2, 5)
    # the post's apparent area grows as the camera comes down (depth 0.23 m -> 0.14 m: about 2.7 x)
    assert np.all(np.diff(area, axis=1) >= 0) and np.all(area[:, -1] > 2.0 * area[:, 0])


def test_sor_shows_the_sphere_and_smor_the_distractors(scenes):
    dis = scenes.distract.info.distractors
    assert dis[0].shape == "sphere" and scenes.sphere_radius == dis[0].size[0]
    off, dp, traj = D.sor_set(jax.random.key(2), scenes, 1, 21, 0.08, 8.0, 0.4, (0.08, 0.12))
    dpn = np.asarray(dp)
    assert np.all(dpn[:, 1:, :2] == D.PARK)                      # only the sphere is on the table
    xy = dpn[:, 0, :2]
    step = np.diff(xy, axis=0)
    assert np.allclose(step, step[0], atol=1e-5)                 # straight path, constant speed
    assert np.min(np.linalg.norm(xy, axis=1)) > D.peg_radius(scenes.distract) + scenes.sphere_radius
    T = D.gripper_poses(off, 0.15)
    sor = np.asarray(D.render_images(scenes.distract, T, dp))
    clean = np.asarray(D.render_images(scenes.clean, T))
    changed = np.array([np.sum(np.any(np.abs(a - b) > 1e-4, -1)) for a, b in zip(sor, clean)])
    assert changed[0] == 0 and changed[-1] == 0                  # enters and leaves the frame
    assert changed[10] > 0 and np.sum(changed > 0) >= 3
    # the changed pixels carry the sphere's colour (shaded: a positive multiple of its rgb)
    m = scenes.distract.mj_model
    gid = [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body(dis[0].body).id][0]
    rgb = np.asarray(m.mat_rgba[m.geom_matid[gid]][:3] if m.geom_matid[gid] >= 0 else m.geom_rgba[gid][:3])
    k = int(np.argmax(changed))
    px = sor[k][np.any(np.abs(sor[k] - clean[k]) > 1e-4, -1)]
    cos = (px @ rgb) / (np.linalg.norm(px, axis=1) * np.linalg.norm(rgb) + 1e-12)
    assert np.median(cos) > 0.99

    off, dp = D.smor_set(jax.random.key(3), scenes, 6, 0.08, 8.0, (0.08, 0.16))
    dpn = np.asarray(dp)
    assert np.all(dpn[:, 0, :2] == D.PARK)                      # the sor sphere is hidden
    d = np.linalg.norm(dpn[:, 1:, :2], axis=-1)
    assert np.all(d >= 0.08 - 1e-6) and np.all(d <= 0.16 + 1e-6)
    T = D.gripper_poses(off, 0.15)
    smor = np.asarray(D.render_images(scenes.distract, T, dp))
    clean = np.asarray(D.render_images(scenes.clean, T))
    changed = np.array([np.sum(np.any(np.abs(a - b) > 1e-4, -1)) for a, b in zip(smor, clean)])
    assert np.all(changed > 0)


def test_render_rejects_bad_input(scenes):
    with pytest.raises(ValueError, match="T_world_ee"):
        D.render_images(scenes.clean, jnp.eye(4))
    with pytest.raises(ValueError, match="distractor_poses"):
        D.render_images(scenes.distract, jnp.eye(4)[None], jnp.zeros((1, 2, 3)))
    with pytest.raises(ValueError, match="supersample"):
        D.render_images(scenes.clean, jnp.eye(4)[None], supersample=3)


def test_config_files_and_thesis_sizes():
    small = cfglib.load_config(ringpeg.RingpegConfig, ROOT / "configs" / "ringpeg.toml")
    assert small == ringpeg.RingpegConfig()
    thesis = cfglib.load_config(ringpeg.RingpegConfig, ROOT / "configs" / "ringpeg_thesis.toml")
    d = thesis.data
    assert (d.image_size, d.n_train, d.train_z, d.train_half_range, d.yaw_range_deg) == (128, 8000, 0.15, 0.08, 8.0)
    assert (d.hr_traj, d.hr_steps, d.hr_z_start, d.hr_z_end) == (10, 50, 0.20, 0.11)
    assert thesis.deep_ensemble.members == 20 and thesis.mimo.heads == 3 and thesis.mc_dropout.passes == 20
    # beta-NLL with beta = 1: the plain NLL leaves yaw unlearned (docs/results-ringpeg.md)
    assert (thesis.deep_ensemble.loss, thesis.deep_ensemble.beta, thesis.train.unroll) == ("beta_nll", 1.0, 1)
    assert ringpeg.settings_for(cfglib.load_config(ringpeg.RingpegConfig, None, ["train.unroll=3"])).unroll == 3
    de = ringpeg.params_per_network(thesis, "deep_ensemble")
    mc = ringpeg.params_per_network(thesis, "mc_dropout")
    mi = ringpeg.params_per_network(thesis, "mimo")
    assert 0.85e6 < de < 0.95e6 and 2.9e6 < mc < 3.1e6 and 2.9e6 < mi < 3.1e6
    with pytest.raises(ValueError, match="n_train"):
        cfglib.load_config(ringpeg.RingpegConfig, None, ["data.n_train=10", "train.batch_size=32"])
    with pytest.raises(ValueError, match="methods"):
        cfglib.load_config(ringpeg.RingpegConfig, None, ['methods=["svgd"]'])


def test_small_run_end_to_end(tmp_path):
    cfg = cfglib.load_config(ringpeg.RingpegConfig, None, [
        "data.image_size=24", "data.supersample=1", "data.n_train=160", "data.n_test=40", "data.hr_traj=2",
        "data.hr_steps=10", "data.sor_passes=1", "data.sor_steps=20", "data.smor_n=20", "data.smor_objects=2",
        "train.epochs=2", "deep_ensemble.members=2", "mc_dropout.passes=4", "mimo.heads=2", "predict_batch=64",
        "seeds=2"])
    res = ringpeg.run(cfg, tmp_path, progress=False)
    data = json.loads((tmp_path / "results.json").read_text())
    assert (tmp_path / "config.toml").exists()
    assert set(data["metrics"]) == set(ringpeg.METHODS)
    assert data["data"]["sizes"] == {"train": 160, "id": 40, "hr": 20, "sor": 20, "smor": 20}
    for f in ("fig4_7_9_examples.png", "fig4_8_error_std.png", "fig4_10_std_change.png", "fig4_11_x_profiles.png"):
        assert f in data["figures"] and (tmp_path / f).stat().st_size > 1000
    for name in ringpeg.METHODS:
        m = data["metrics"][name]
        assert set(m) == set(ringpeg.SETS)
        for s in ringpeg.SETS:
            for j, o in enumerate(ringpeg.OUTPUTS):
                r = m[s][o]
                assert r["finite"] and {"nll", "miscal_area", "rmse", "coverage_95"} <= set(r["all"])
                mean = np.asarray(data["predictions"][name][s]["mean"])[:, j]
                std = np.asarray(data["predictions"][name][s]["std"])[:, j]
                y = np.asarray(data["labels"][s])[:, j]
                assert r["mae"] == pytest.approx(np.mean(np.abs(y - mean)), rel=1e-3, abs=1e-4)
                if s != "id":
                    assert 0.0 <= r["ood_auroc"] <= 1.0
                    std_id = np.asarray(data["predictions"][name]["id"]["std"])[:, j]
                    assert r["std_change_pct"] == pytest.approx(100 * (std.mean() / std_id.mean() - 1), abs=0.05)
                    assert r["fit_ood"]["n"] == len(y) and r["fit_id"]["n"] == 40
    # labels in report units: cm within the 8 cm range, deg within 8 deg; hr heights 0.20 -> 0.11
    lab = np.asarray(data["labels"]["id"])
    assert np.all(np.abs(lab[:, :2]) <= 8.0 + 1e-3) and np.all(np.abs(lab[:, 2]) <= 8.0 + 1e-3)
    assert data["z"]["hr"][0] == pytest.approx(0.20) and data["z"]["hr"][9] == pytest.approx(0.11)
    assert res["summary"]["best"].keys() >= {"ood_auroc_mean", "id_pearson_r_mean"}
    assert data["params_per_network"]["deep_ensemble"] > 0
    # two training seeds on the same rendered data: seed 0 is what the metrics above are, seed 1 differs
    assert data["seeds"] == 2 and len(data["timing"]["train_s_per_seed"]["mimo"]) == 2
    for name in ringpeg.METHODS:
        over = data["summary_over_seeds"][name]["ood_auroc_mean"]
        assert over["per_seed"][0] == pytest.approx(data["summary"]["per_method"][name]["ood_auroc_mean"])
        assert over["per_seed"][0] != over["per_seed"][1]
        assert over["lo"] <= over["mean"] <= over["hi"] and over["mean"] == pytest.approx(np.mean(over["per_seed"]))
    rows = data["claims"]
    assert len(rows) == 5 * 4 + 4 * 4 + 4 * 4
    r = next(r for r in rows if (r["claim"], r["set"], r["output"]) == ("mimo_most_ood_sensitive", "hr", "x"))
    m = data["metrics"]
    expect = m["mimo"]["hr"]["x"]["ood_auroc"] - max(m[k]["hr"]["x"]["ood_auroc"] for k in ("deep_ensemble",
                                                                                         "mc_dropout"))
    assert r["per_seed"][0] == pytest.approx(expect) and len(r["per_seed"]) == 2
    assert {r["verdict"] for r in rows} <= {"reproduced", "not reproduced", "inconclusive"}
    assert "mcd_least_ood_sensitive" in data["claims_table"]
    rec = data["recalibration"]["deep_ensemble"]["yaw"]
    assert rec["n_fit"] == 20 and set(rec["sets"]) == {"id_rest", "hr", "sor", "smor"}
    assert {"raw", "std_scaled", "isotonic"} <= set(rec["sets"]["hr"]) and rec["std_scale"] > 0


def test_claim_rows_verdicts_on_synthetic_seeds():
    """The claim table's statistic and verdict on made-up per-seed metrics: MIMO clearly ahead on every seed
    is reproduced, clearly behind is not, a coin flip is inconclusive; without all three methods, no rows."""
    from arj.experiments._ringpeg_claims import claim_rows

    def metrics(auroc, r):
        sets = ("id",) + ringpeg.OOD_SETS
        return {s: {o: {"ood_auroc": auroc, "pearson_r": r} for o in ringpeg.OUTPUTS} for s in sets}

    rng = np.random.default_rng(0)

    def table(mimo_gap):
        return {"deep_ensemble": [metrics(0.7 + 0.01 * rng.standard_normal(), 0.3) for _ in range(5)],
                "mc_dropout": [metrics(0.6, 0.2) for _ in range(5)],
                "mimo": [metrics(0.7 + g, 0.1) for g in mimo_gap]}

    def verdict(rows, claim):
        return next(r for r in rows if (r["claim"], r["set"], r["output"]) == (claim, "ood", "mean"))

    ahead = claim_rows(table([0.1, 0.12, 0.09, 0.11, 0.1]))
    assert verdict(ahead, "mimo_most_ood_sensitive")["verdict"] == "reproduced"
    assert verdict(ahead, "mcd_least_ood_sensitive")["verdict"] == "reproduced"     # 0.6 below 0.7 and 0.8
    assert verdict(ahead, "de_ranks_errors")["verdict"] == "reproduced"            # R 0.3 vs 0.2 / 0.1
    behind = claim_rows(table([-0.1, -0.12, -0.09, -0.11, -0.1]))
    v = verdict(behind, "mimo_most_ood_sensitive")
    assert v["verdict"] == "not reproduced" and v["hi"] < 0 and len(v["per_seed"]) == 5
    coin = claim_rows(table([0.05, -0.05, 0.04, -0.06, 0.01]))
    assert verdict(coin, "mimo_most_ood_sensitive")["verdict"] == "inconclusive"
    one = {k: v[:1] for k, v in table([0.1] * 5).items()}
    assert verdict(claim_rows(one), "mimo_most_ood_sensitive")["verdict"] == "inconclusive"   # one seed: no CI
    assert claim_rows({k: v for k, v in table([0.1] * 5).items() if k != "mimo"}) == []


def test_seed_values_are_the_per_seed_metrics_the_figures_spread():
    """``seed_values`` (what Figures 4.8 / 4.10 draw the seed spread from) is [seeds, outputs] in seed order."""
    runs = [{"sor": {o: {"std_change_pct": 10.0 * k + j} for j, o in enumerate(ringpeg.OUTPUTS)}} for k in range(3)]
    v = ringpeg.seed_values({"mimo": runs}, "mimo", "sor", "std_change_pct")
    assert v.shape == (3, 3) and v.dtype == np.float64
    np.testing.assert_array_equal(v, [[0, 1, 2], [10, 11, 12], [20, 21, 22]])
