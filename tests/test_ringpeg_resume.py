"""arj.experiments.ringpeg: a multi-seed study saves each finished seed (seeds/seed_K.json + .npz) and
``arj run ringpeg --out DIR --resume`` continues an interrupted run to the same results as an uninterrupted
one; a resume with another config, of a finished run, or a plain run over a folder holding seeds is refused."""
import json

import pytest

from arj import cli
from arj import config as cfglib
from arj.experiments import ringpeg
from arj.io import OutDirError

# the sizes of tests/test_ringpeg.py::test_small_run_end_to_end (figures aside): the two modules' rendering,
# training and prediction programs are the same ones, compiled once for the suite
TINY = ["data.image_size=24", "data.supersample=1", "data.n_train=160", "data.n_test=40", "data.hr_traj=2",
        "data.hr_steps=10", "data.sor_passes=1", "data.sor_steps=20", "data.smor_n=20", "data.smor_objects=2",
        "train.epochs=2", "deep_ensemble.members=2", "mc_dropout.passes=4", "mimo.heads=2", "predict_batch=64",
        "seeds=2", "figures=false"]


def _same(a, b):
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)   # NaN-safe


def test_interrupted_run_resumes_to_the_uninterrupted_results(tmp_path, monkeypatch):
    cfg = cfglib.load_config(ringpeg.RingpegConfig, None, TINY)
    full = ringpeg.run(cfg, tmp_path / "full", progress=False)
    assert sorted(p.name for p in (tmp_path / "full" / "seeds").iterdir()) == [
        "seed_0.json", "seed_0.npz", "seed_1.json", "seed_1.npz"]
    assert full["timing"]["resumed_seeds"] == []

    # the same run killed once seed 0 is saved
    save = ringpeg._save_seed

    def save_then_die(out, k, rec, preds):
        save(out, k, rec, preds)
        raise KeyboardInterrupt

    cut = tmp_path / "cut"
    monkeypatch.setattr(ringpeg, "_save_seed", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        cli.run_study("ringpeg", None, TINY, cut, progress=False)
    monkeypatch.setattr(ringpeg, "_save_seed", save)
    assert (cut / "seeds" / "seed_0.json").exists() and not (cut / "seeds" / "seed_1.json").exists()
    assert not (cut / "results.json").exists()

    # a plain run over it is refused (it would mix), so is a resume with another config
    assert cli.main(["run", "ringpeg", "--out", str(cut), *TINY]) == 2
    with pytest.raises(OutDirError, match="interrupted run"):
        ringpeg.run(cfg, cut, progress=False)
    assert cli.main(["run", "ringpeg", "--out", str(cut), "--resume", *TINY, "train.lr=0.01"]) == 2
    with pytest.raises(OutDirError, match="train.lr"):
        ringpeg.check_resume(cfglib.load_config(ringpeg.RingpegConfig, None, TINY + ["train.lr=0.01"]), cut)

    # resumed: seed 0 loaded, seed 1 trained; the same numbers as the uninterrupted run
    assert cli.main(["run", "ringpeg", "--out", str(cut), "--resume", "--quiet", *TINY]) == 0
    res = json.loads((cut / "results.json").read_text())
    assert res["timing"]["resumed_seeds"] == [0]
    saved = json.loads((cut / "seeds" / "seed_0.json").read_text())
    assert res["timing"]["train_s_per_seed"]["mimo"][0] == saved["train_s"]["mimo"]     # the earlier run's time
    for key in ("metrics", "summary", "summary_over_seeds", "claims", "recalibration", "predictions",
                "final_train_loss"):
        assert _same(res[key], full[key]), key
    # finished: a second resume is refused (results are never overwritten)
    with pytest.raises(OutDirError, match="finished"):
        ringpeg.check_resume(cfg, cut)


def test_resume_with_more_seeds_and_a_seed_file_of_another_config(tmp_path):
    """Only seeds / figures may change on a resume; a seed file whose own config differs is refused."""
    one = cfglib.load_config(ringpeg.RingpegConfig, None, TINY + ["seeds=1"])
    ringpeg.run(one, tmp_path / "a", progress=False)
    b = tmp_path / "b"
    b.mkdir()
    (b / "seeds").mkdir()
    for f in ("config.toml", "seeds/seed_0.json", "seeds/seed_0.npz"):
        (b / f).write_bytes((tmp_path / "a" / f).read_bytes())
    two = cfglib.load_config(ringpeg.RingpegConfig, None, TINY)
    assert ringpeg.check_resume(two, b) == b                  # seeds 1 -> 2: allowed
    rec = json.loads((b / "seeds" / "seed_0.json").read_text())
    rec["config"]["train"]["epochs"] = 7
    (b / "seeds" / "seed_0.json").write_text(json.dumps(rec))
    with pytest.raises(OutDirError, match="another config"):
        ringpeg.run(two, b, progress=False, resume=True)
