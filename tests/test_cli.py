"""The ``arj`` command through ``arj.cli.main`` and the installed console script: --help, one-line user
errors, ``arj run`` / ``arj demo`` result folders (also without matplotlib), ``arj bench``, and every
``configs/*.toml`` loading into its study's config."""
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from arj import cli
from arj.config import load_config, to_dict
from arj.io import read_jsonl

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["seeds=1", "data.sizes=[20]", "train.epochs=2", "data.test_points=20", "mc_dropout.passes=4",
         "deep_ensemble.members=2", "mimo.heads=2"]
ARJ = Path(sys.executable).parent / "arj"


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
    return out


def test_every_config_file_loads_into_its_studys_defaults():
    files = sorted((ROOT / "configs").glob("*.toml"))
    assert files, "no config files"
    for f in files:
        study, _, variant = f.stem.partition("_")
        study = f.stem if f.stem in cli.STUDIES else study
        assert study in cli.STUDIES, f"{f.name}: no study {study!r} in arj.cli.STUDIES"
        _, cls = cli.study_module(study)
        cfg = load_config(cls, f)  # a variant (STUDY_NAME.toml, e.g. ringpeg_thesis.toml) must load too
        if study == f.stem:
            assert cfg == cls(), f"{f.name} differs from the defaults of {cls.__name__}"
            # the file spells out every field (it documents the defaults)
            assert set(_flat(tomllib.loads(f.read_text()))) == set(_flat(to_dict(cls()))), f.name


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["sweep", "--help"], ["bench", "--help"],
                                  ["demo", "--help"], ["studies", "--help"]])
def test_help_everywhere(argv, capsys):
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: arj") and ("COMMAND" in out or argv[0] in out)


def _bad_spec(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('study = "uq1d"\n[grid\n')
    return str(p)


def _bad_axis(tmp_path):
    p = tmp_path / "axis.toml"
    p.write_text('study = "uq1d"\n[grid]\n"train.nope" = [1, 2]\n')
    return str(p)


@pytest.mark.parametrize("argv, msg", [
    ([], "required: COMMAND"),
    (["frobnicate"], "invalid choice"),
    (["run", "nostudy"], "unknown study 'nostudy'; available studies: "),
    (["run", "ghost"], "study 'ghost' is not available in this version of arj (arj.experiments.ghost is missing)"),
    (["run", "uq1d", "nope=1"], "unknown key(s) nope; valid keys: methods"),
    (["run", "uq1d", "train.nope=1"], "unknown key(s) train.nope"),
    (["run", "uq1d", "train.lr=-1"], "train.lr: -1.0 is out of range, expected > 0.0"),
    (["run", "uq1d", "deep_ensemble.members=0"], "deep_ensemble.members"),
    (["run", "uq1d", "train.lr=fast"], "train.lr: expected a number"),
    (["run", "uq1d", "justaword"], "expected key=value"),
    (["run", "uq1d", "--config", "/nonexistent/uq1d.toml"], "does not exist"),
    (["run", "uq1d", "--bogus"], "unrecognized arguments: --bogus"),
    (["sweep", "/nonexistent/spec.toml"], "does not exist"),
    (["sweep", _bad_spec], "not valid TOML"),
    (["sweep", _bad_axis], "train.nope"),
    (["sweep", str(ROOT / "sweeps" / "uq1d_lr_seeds.toml"), "--out", "/nonexistent/x", "--devices", "9"],
     "devices=9: expected 1..1"),
    (["sweep", str(ROOT / "sweeps" / "uq1d_lr_seeds.toml"), "--summary", "--out", "/nonexistent/x"], "no results yet"),
    (["bench", "no_such_benchmark"], "unknown benchmark 'no_such_benchmark'; benchmarks:"),
])
def test_user_errors_are_one_line_without_traceback(argv, msg, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(cli.STUDIES, "ghost", ("arj.experiments.ghost", "GhostConfig"))   # a study not written yet
    argv = [a(tmp_path) if callable(a) else a for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("arj: error: "), err
    assert msg in lines[0] and "Traceback" not in err
    if argv[:2] == ["run", "nostudy"]:
        assert "uq1d" in lines[0] and "ghost" not in lines[0]


def test_run_writes_config_results_figures_and_log(tmp_path, capsys):
    cfg_file = tmp_path / "mine.toml"
    cfg_file.write_text("[train]\nlr = 0.005\nepochs = 7\n")
    out = tmp_path / "run"
    assert cli.main(["run", "uq1d", "--config", str(cfg_file), "--out", str(out), "--quiet", *SMALL]) == 0
    assert f"results: {out / 'results.json'}" in capsys.readouterr().out
    _, cls = cli.study_module("uq1d")
    saved = load_config(cls, out / "config.toml")
    assert saved.train.lr == 0.005 and saved.train.epochs == 2           # defaults < file < overrides
    assert saved == load_config(cls, cfg_file, SMALL)
    res = json.loads((out / "results.json").read_text())
    assert set(res["runs"]) == {"deep_ensemble", "mc_dropout", "mimo"} and len(res["runs"]["mimo"]["20"]) == 1
    assert res["figures"] and all((out / f).read_bytes()[:4] == b"\x89PNG" for f in res["figures"])
    assert "arj run uq1d" in (out / "log.txt").read_text()


def test_demo_runs_its_study_and_skips_figures_without_matplotlib(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)       # `import matplotlib` now raises ImportError
    out = tmp_path / "demo"
    demo_small = ["scenes=1", "gripper.width=48", "gripper.height=27", "live.pixel_size=0.01",   # the smallest
                  "guided.factor=4", "guided.pairs=40", "guided.renderer.steps=4",               # sizes that run
                  "guided.renderer.eval_every=2", "guided.renderer.widths=[8,8]", "guided.explore.steps=3"]
    assert cli.main(["demo", "--out", str(out), "--quiet", *demo_small]) == 0
    cap = capsys.readouterr()
    warnings = [ln for ln in cap.err.splitlines() if "matplotlib" in ln]
    assert len(warnings) == 1 and "figures skipped" in warnings[0]
    assert (out / "results.json").exists() and (out / "config.toml").exists() and not list(out.glob("*.png"))
    assert (out / "demo_mug.npz").exists()                               # the recorded demonstration
    assert (out / "renderer_mug.npz").exists()                           # the demo explores with the guided walk
    saved = json.loads((out / "results.json").read_text())["objects"]["mug"]
    assert saved["explorer"] == "guided" and saved["renderer"]["n_train"] > 0
    assert "Ours (arj)" in cap.out and "mug" in cap.out                  # the printed table
    # `arj demo` runs whatever DEMO_STUDY names
    monkeypatch.setitem(cli.STUDIES, "ghost", ("arj.experiments.ghost", "GhostConfig"))
    monkeypatch.setattr(cli, "DEMO_STUDY", "ghost")
    assert cli.main(["demo", "--out", str(tmp_path / "d2"), "--quiet"]) == 2
    assert "study 'ghost' is not available" in capsys.readouterr().err


def test_studies_lists_uq1d(capsys, monkeypatch):
    monkeypatch.setitem(cli.STUDIES, "ghost", ("arj.experiments.ghost", "GhostConfig"))
    assert cli.main(["studies"]) == 0
    lines = capsys.readouterr().out.splitlines()
    uq = [ln for ln in lines if ln.startswith("uq1d ")]
    assert len(uq) == 1 and "configs/uq1d.toml" in uq[0] and "not available" not in uq[0]
    assert [ln for ln in lines if ln.startswith("ghost ")][0].endswith("(not available yet)")


def test_bench_runs_a_benchmark_and_prints_json_last(capsys):
    assert cli.main(["bench", "sweep", "--quick", "--repeats", "1", "--sequential", "2"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("runs", "groups", "vmapped_s", "sequential_s", "speedup", "devices", "models_per_s"):
        assert k in last
    assert last["runs"] == 32 and last["groups"] == 1 and last["vmapped_s"] > 0
    assert last["max_rel_diff_vmapped_vs_sequential_nll"] < 1e-3


def test_console_script_sweep_summary_and_errors(tmp_path):
    assert ARJ.exists(), f"the arj console script is not installed next to {sys.executable}"
    env = dict(os.environ, JAX_PLATFORMS="cpu", ARJ_PROGRESS="0")
    bad = subprocess.run([str(ARJ), "run", "nostudy"], capture_output=True, text=True, env=env, timeout=120)
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "unknown study" in bad.stderr
    spec = str(ROOT / "sweeps" / "uq1d_lr_seeds.toml")
    small = ["--seeds", "1", "train.epochs=1", "data.test_points=20", "mc_dropout.passes=4"]
    run = subprocess.run([str(ARJ), "sweep", spec, "--out", str(tmp_path), "--quiet", *small], capture_output=True,
                         text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    records = read_jsonl(tmp_path / "results.jsonl")
    assert len(records) == 16 and {r["seed"] for r in records} == {0}
    summ = subprocess.run([str(ARJ), "sweep", spec, "--out", str(tmp_path), "--summary", *small],
                          capture_output=True, text=True, env=env, timeout=120)
    assert summ.returncode == 0, summ.stderr[-3000:]
    lines = summ.stdout.splitlines()
    assert "sorted by mc_dropout.160.all.nll" in lines[0]
    means = [float(ln.split()[2]) for ln in lines[3:19]]
    assert len(means) == 16 and means == sorted(means)
    assert (tmp_path / "summary.png").exists()
