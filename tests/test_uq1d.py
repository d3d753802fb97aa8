"""arj.experiments.uq1d: config file and validation, a small end-to-end run (results, figures, config), the
sweep pieces (build_train / evaluate under one vmapped call) and the command line."""
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arj import config as cfglib
from arj.experiments import uq1d

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["seeds=2", "data.sizes=[10, 20]", "train.epochs=2", "data.test_points=30", "mc_dropout.passes=4",
         "deep_ensemble.members=3", "mimo.heads=3"]


def test_config_file_matches_defaults_and_validates():
    c = cfglib.load_config(uq1d.Uq1dConfig, ROOT / "configs" / "uq1d.toml")
    d = uq1d.Uq1dConfig()
    assert c == d
    assert d.data.sizes == (20, 160, 1280) and d.model.hidden == (50, 50) and d.train.lr == 1e-2
    assert d.train.batch_size == 5 and d.train.epochs == 40 and d.seeds == 5
    assert d.deep_ensemble.members == 5 and d.mc_dropout.rate == 0.2 and d.mc_dropout.passes == 20
    assert d.mimo.heads == 5 and d.data.noise_std == 3.0
    o = cfglib.load_config(uq1d.Uq1dConfig, None, ["train.lr=3e-3", "mimo.heads=2"])
    assert o.train.lr == 3e-3 and o.mimo.heads == 2
    for bad, msg in (("seeds=0", "seeds"), ("mc_dropout.rate=1.0", "mc_dropout.rate"),
                     ("train.lr=-1", "train.lr"), ("methods=[\"svgd\"]", "methods"),
                     ("mc_dropout.loss=\"nll\"", "loss/head"), ("data.sizes=[3]", "batch_size")):
        with pytest.raises(ValueError, match=msg):
            cfglib.load_config(uq1d.Uq1dConfig, None, [bad])


def test_small_run_writes_results_and_figures(tmp_path):
    cfg = cfglib.load_config(uq1d.Uq1dConfig, None, SMALL)
    res = uq1d.run(cfg, tmp_path, progress=False)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["runs"].keys() == {"deep_ensemble", "mc_dropout", "mimo"}
    for name in uq1d.METHODS:
        for size in ("10", "20"):
            runs = data["runs"][name][size]
            assert [r["seed"] for r in runs] == [0, 1]
            for r in runs:
                assert r["finite"] and 0.0 <= r["ood_auroc"] <= 1.0
                assert set(r) >= {"all", "id", "ood", "fit_id", "fit_ood", "noisy", "std_ratio_ood_id"}
                assert r["fit_id"]["n"] + r["fit_ood"]["n"] == 30
            agg = data["aggregate"][name][size]
            vals = [r["all"]["nll"] for r in runs]
            np.testing.assert_allclose(agg["all.nll"]["mean"], np.mean(vals))
            np.testing.assert_allclose(agg["all.nll"]["std"], np.std(vals))
    # seeds differ, and DE (heteroscedastic) reports aleatoric variance: epistemic fraction < 1
    de = data["runs"]["deep_ensemble"]["20"]
    assert de[0]["all"]["rmse"] != de[1]["all"]["rmse"]
    assert de[0]["epistemic_fraction"] < 1.0
    np.testing.assert_allclose(data["runs"]["mc_dropout"]["20"][0]["epistemic_fraction"], 1.0, rtol=1e-5)
    assert res["summary"]["best"]["20"]["all.nll"] in uq1d.METHODS
    for f in ("fig4_4_data.png", "fig4_5_n10.png", "fig4_5_n20.png", "fig4_6.png"):
        assert (tmp_path / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cfglib.load_config(uq1d.Uq1dConfig, tmp_path / "config.toml") == cfg
    assert len(data["predictions"]["mimo"]["10"]["mean"]) == 30


def test_sweep_pieces_vmapped_over_seeds_lr_dropout():
    cfg = cfglib.load_config(uq1d.Uq1dConfig, None, SMALL)
    train, hyper = uq1d.build_train(cfg, "mc_dropout")
    np.testing.assert_allclose(float(hyper.dropout_rate), 0.2)
    np.testing.assert_allclose(float(hyper.lr), 1e-2)
    combos = [(s, lr, r) for s in (0, 1) for lr in (1e-2, 1e-3) for r in (0.1, 0.3)]
    seeds = [c[0] for c in combos]
    data = uq1d.make_datasets(cfg, 20, seeds)
    keys = uq1d.train_keys(cfg, 20, seeds)
    hypers = uq1d.uq.stack_hypers([hyper._replace(lr=jnp.float32(lr), dropout_rate=jnp.float32(r))
                                   for _, lr, r in combos])
    params, met = jax.jit(jax.vmap(train))(keys, data, hypers)
    assert met["loss"].shape == (8, 2)
    scores = uq1d.evaluate(cfg, "mc_dropout", params, hypers, keys)
    assert len(scores) == 8 and all(s["finite"] for s in scores)
    assert len({round(s["all"]["rmse"], 6) for s in scores}) == 8
    # the same seed and hyper give the same numbers as the study's own path
    np.testing.assert_allclose(np.asarray(data.x[0]), uq1d.make_dataset(cfg, 20, 0).x)


def test_cli_main(tmp_path, capsys):
    rc = uq1d.main(["--out", str(tmp_path), "--quiet", *SMALL, "figures=false", "methods=[\"mimo\"]"])
    assert rc == 0 and (tmp_path / "results.json").exists()
    assert "MIMO" in capsys.readouterr().out
    assert uq1d.main(["--out", str(tmp_path), "seeds=-1"]) == 2


def test_train_group_traced_values_change_results():
    cfg = cfglib.load_config(uq1d.Uq1dConfig, None, SMALL + ["data.sizes=[10]", "methods=[\"mc_dropout\", \"mimo\"]"])
    res = uq1d.train_group(cfg, np.array([0, 0, 1]), {"train.lr": np.array([1e-2, 1e-3, 1e-2]),
                                                      "mc_dropout.rate": np.array([0.2, 0.2, 0.4])})
    assert len(res) == 3 and set(res[0]) == {"mc_dropout", "mimo"}
    nll = [r["mc_dropout"]["10"]["all"]["nll"] for r in res]
    assert len(set(nll)) == 3
    # the run with the config's own values equals the study's path for seed 0
    train, hyper = uq1d.build_train(cfg, "mimo")
    p, _ = jax.jit(train)(uq1d.train_keys(cfg, 10, [0])[0], uq1d.uq.Data(*[a[0] for a in uq1d.make_datasets(cfg, 10, [0])]),
                          hyper)
    ref = uq1d.evaluate(cfg, "mimo", jax.tree_util.tree_map(lambda a: a[None], p),
                        jax.tree_util.tree_map(lambda a: a[None], hyper), uq1d.train_keys(cfg, 10, [0]))[0]
    np.testing.assert_allclose(res[0]["mimo"]["10"]["all"]["nll"], ref["all"]["nll"], rtol=1e-4)
    with pytest.raises(ValueError, match="cannot be traced"):
        uq1d.train_group(cfg, np.array([0]), {"model.hidden": np.array([3.0])})
