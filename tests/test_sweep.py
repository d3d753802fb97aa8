"""arj.sweep: spec parsing and errors, expansion and grouping, 4 CPU devices == 1 device (seed for seed), a
sweep killed with SIGKILL after its first group and started again, the summary table and plot."""
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from arj import sweep
from arj.config import ConfigError
from arj.experiments import uq1d
from arj.io import read_jsonl

ROOT = Path(__file__).resolve().parent.parent
TINY = """
[overrides]
methods = ["mc_dropout"]
"data.sizes" = [20]
"train.epochs" = 2
"data.test_points" = 20
"mc_dropout.passes" = 4
figures = false
"""


def _spec(tmp_path, body, name="s.toml", tiny=True):
    p = tmp_path / name
    p.write_text(textwrap.dedent(body) + (TINY if tiny else ""))
    return p


def _env(**extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", ARJ_PROGRESS="0", PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)
    env.update(extra)
    return env


def _leaves(d, prefix=""):
    for k, v in sorted(d.items()):
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            yield f"{prefix}{k}", float(v)


@pytest.mark.parametrize("body, msg", [
    ('name = "x"\n', "'study' is required"),
    ('study = "uq1d"\ncolour = 3\n', "unknown key.*colour.*valid keys"),
    ('study = "uq1d"\nseeds = 0\n', "seeds"),
    ('study = "uq1d"\nseeds = [1, 1]\n', "seeds"),
    ('study = "uq1d"\n[grid]\n"train.lr" = []\n', "grid.train.lr"),
    ('study = "uq1d"\n[random]\nsamples = 2\n[random.axes]\n"train.lr" = { gauss = [0, 1] }\n', "random.axes.train.lr"),
    ('study = "uq1d"\n[random]\nsamples = 2\n[random.axes]\n"train.lr" = { log_uniform = [0.0, 1] }\n', "log_uniform"),
    ('study = "uq1d"\n[random.axes]\n"train.lr" = { uniform = [0, 1] }\n', "random.samples"),
    ('study = "uq1d"\ngoal = "best"\n', "goal"),
    ('study = "uq1d"\nbase = "missing.toml"\n', "base config"),
    ('study = "uq1d"\n[grid\n', "not valid TOML"),
])
def test_malformed_specs_are_rejected(tmp_path, body, msg):
    with pytest.raises(ConfigError, match=msg):
        sweep.load_spec(_spec(tmp_path, body, tiny=False))


@pytest.mark.parametrize("axis, msg", [
    ('"train.nope" = [1]', r"train\.nope.*valid keys"),
    ('"train.lr" = [0.01, -1.0]', r"train\.lr.*out of range"),
    ('"deep_ensemble.members" = [0]', r"deep_ensemble\.members"),
    ('"train.epochs" = ["many"]', r"train\.epochs.*integer"),
])
def test_bad_axis_values_name_the_dotted_key(tmp_path, axis, msg):
    spec = sweep.load_spec(_spec(tmp_path, f'study = "uq1d"\n[grid]\n{axis}\n'))
    with pytest.raises(ConfigError, match=msg):
        sweep.expand_runs(spec)


def test_expand_and_group_split_only_on_shape_changing_keys(tmp_path):
    p = _spec(tmp_path, """
        study = "uq1d"
        seeds = [0, 5]
        [grid]
        "train.lr" = [1e-3, 1e-2, 3e-2]
        "model.hidden" = [[8], [16, 16]]
        [random]
        samples = 2
        seed = 3
        [random.axes]
        "mc_dropout.rate" = { uniform = [0.05, 0.3] }
        "train.weight_decay" = { log_uniform = [1e-6, 1e-3] }
        """)
    spec = sweep.load_spec(p)
    runs = sweep.expand_runs(spec)
    assert len(runs) == 3 * 2 * 2 * 2
    assert [r.seed for r in runs[:4]] == [0, 5, 0, 5]                        # seeds innermost
    assert len({r.run_id for r in runs}) == len(runs)
    assert [r.run_id for r in sweep.expand_runs(sweep.load_spec(p))] == [r.run_id for r in runs]   # stable
    for r in runs:                                                             # the point is in the config
        assert r.config.train.lr == r.point["train.lr"] and r.config.model.hidden == tuple(r.point["model.hidden"])
        assert 0.05 <= r.config.mc_dropout.rate <= 0.3 and 1e-6 <= r.config.train.weight_decay <= 1e-3
        assert r.config.train.epochs == 2 and r.config.methods == ("mc_dropout",)  # the overrides
    groups = sweep.group_runs(runs, uq1d.SWEEP_ADAPTER.traced_keys)
    assert len(groups) == 2 and [len(g) for g in groups] == [12, 12]
    for g in groups:
        assert len({r.config.model.hidden for r in g}) == 1
        assert len({r.config.train.lr for r in g}) == 3 and len({r.config.mc_dropout.rate for r in g}) == 2
    # a different seed list or override changes which runs exist, never the id of an unchanged run
    more = sweep.expand_runs(sweep.load_spec(p, seeds=[0, 5, 9]))
    assert {r.run_id for r in runs} < {r.run_id for r in more}
    other = sweep.expand_runs(sweep.load_spec(p, overrides=["train.epochs=3"]))
    assert not {r.run_id for r in runs} & {r.run_id for r in other}


def test_example_spec_is_lr_x_dropout_x_8_seeds_in_one_group():
    spec = sweep.load_spec(ROOT / "sweeps" / "uq1d_lr_seeds.toml")
    assert spec.study == "uq1d" and spec.axes == ["train.lr", "mc_dropout.rate"] and len(spec.seeds) == 8
    runs = sweep.expand_runs(spec)
    groups = sweep.group_runs(runs, uq1d.SWEEP_ADAPTER.traced_keys)
    assert len(runs) == len(spec.grid["train.lr"]) * len(spec.grid["mc_dropout.rate"]) * 8 and len(groups) == 1
    size = runs[0].config.data.sizes[0]
    assert spec.metric == f"mc_dropout.{size}.all.nll"


DEVICE_SCRIPT = r"""
import json, sys
import jax, numpy as np
from arj import sweep
from arj.jaxcache import enable_compilation_cache
enable_compilation_cache()
spec_path, out = sys.argv[1], sys.argv[2]
assert jax.device_count() == 4, jax.devices()
p1 = sweep.run_sweep(spec_path, out + "/d1", progress=False, devices=1)
p4 = sweep.run_sweep(spec_path, out + "/d4", progress=False)
x = sweep.shard_runs(sweep.make_mesh())(np.zeros((8, 3)))
spec = sweep.load_spec(spec_path)
runs = sweep.expand_runs(spec)
adapter = sweep.adapter_for("uq1d")
alone = sweep.train_runs(spec, [runs[4]], adapter, sweep.shard_runs(sweep.make_mesh(1)), 1)[0]
print(json.dumps({"devices_in_sharding": len(x.sharding.device_set), "shard_rows": x.addressable_shards[0].data.shape[0],
                  "alone_id": runs[4].run_id, "alone": alone}))
"""


def test_four_cpu_devices_give_the_numbers_of_one(tmp_path):
    spec = _spec(tmp_path, """
        study = "uq1d"
        seeds = 3
        [grid]
        "train.lr" = [1e-2, 3e-2]
        """)   # 6 runs: padded to 8 on 4 devices
    script = tmp_path / "devices.py"
    script.write_text(DEVICE_SCRIPT)
    proc = subprocess.run([sys.executable, str(script), str(spec), str(tmp_path)], capture_output=True, text=True,
                          timeout=300, env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info["devices_in_sharding"] == 4 and info["shard_rows"] == 2
    one = {r["run_id"]: r for r in read_jsonl(tmp_path / "d1" / "results.jsonl")}
    four = {r["run_id"]: r for r in read_jsonl(tmp_path / "d4" / "results.jsonl")}
    assert len(one) == len(four) == 6 and one.keys() == four.keys()
    assert {r["devices"] for r in one.values()} == {1} and {r["devices"] for r in four.values()} == {4}
    nlls = set()
    for rid in one:
        a, b = dict(_leaves(one[rid]["metrics"])), dict(_leaves(four[rid]["metrics"]))
        assert a.keys() == b.keys() and len(a) > 20
        np.testing.assert_allclose([b[k] for k in a], [a[k] for k in a], rtol=1e-5, atol=1e-6, err_msg=rid)
        nlls.add(a["mc_dropout.20.all.nll"])
    assert len(nlls) == 6                                   # seeds and learning rates really differ
    # a run trained alone (a group of one) gives the numbers it got inside the vmapped group
    a, b = dict(_leaves(one[info["alone_id"]]["metrics"])), dict(_leaves(info["alone"]))
    np.testing.assert_allclose([b[k] for k in a], [a[k] for k in a], rtol=1e-4, atol=1e-5)


def test_killed_sweep_resumes_without_losing_or_repeating_runs(tmp_path):
    spec = _spec(tmp_path, """
        study = "uq1d"
        seeds = 2
        [grid]
        "train.epochs" = [1, 200]
        "train.lr" = [1e-2, 3e-2]
        """)   # epochs changes the scan length: 2 groups of 4 runs, the second one slow
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "arj.cli", "sweep", str(spec), "--out", str(out), "--quiet"]
    results = out / "results.jsonl"
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env())
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if results.exists() and results.read_bytes().count(b"\n") >= 4:
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the sweep finished before it could be killed mid-way"
        proc.send_signal(signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    first = results.read_bytes()
    lines = read_jsonl(results)
    assert len(lines) == 4 and {r["group"] for r in lines} == {0}            # exactly the first group landed
    assert not list(out.glob(".results.jsonl.*"))                            # no temp file left behind
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=_env())
    assert again.returncode == 0, again.stderr[-3000:]
    assert "4 done, 4 to train in 1 group(s)" in again.stderr
    final = read_jsonl(results)
    ids = [r["run_id"] for r in final]
    assert len(ids) == len(set(ids)) == 8
    assert set(ids) == {r.run_id for r in sweep.expand_runs(sweep.load_spec(spec))}
    assert results.read_bytes().startswith(first)                            # the first group is untouched
    assert {r["config"]["train"]["epochs"] for r in final[4:]} == {200}
    # a third start has nothing left to do and changes nothing
    third = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=_env())
    assert third.returncode == 0 and "8 done, 0 to train" in third.stderr
    assert len(read_jsonl(results)) == 8


def test_summary_table_is_sorted_and_plotted(tmp_path, capsys):
    spec = _spec(tmp_path, """
        study = "uq1d"
        seeds = 2
        metric = "mc_dropout.20.id.rmse"
        [grid]
        "train.lr" = [3e-3, 3e-2]
        "mc_dropout.rate" = [0.1, 0.3]
        """)
    out = tmp_path / "out"
    sweep.run_sweep(spec, out, progress=False)
    records = read_jsonl(out / "results.jsonl")
    assert len(records) == 8 and (out / "spec.toml").exists() and (out / "base_config.toml").exists()
    capsys.readouterr()
    rows = sweep.print_summary(spec, out)
    text = capsys.readouterr().out
    assert len(rows) == 4 and all(r["seeds"] == 2 for r in rows)
    means = [r["mean"] for r in rows]
    assert means == sorted(means)
    for r in rows:   # each row's mean is the mean over its seeds of the metric in the results file
        vals = [x["metrics"]["mc_dropout"]["20"]["id"]["rmse"] for x in records if x["point"] == r["point"]]
        assert math.isclose(r["mean"], float(np.mean(vals)), rel_tol=1e-12)
    table = text.splitlines()
    assert "train.lr" in table[1] and "mc_dropout.rate" in table[1] and "mc_dropout.20.id.rmse mean" in table[1]
    assert f"{rows[0]['mean']:.5g}" in table[3] and f"{rows[-1]['mean']:.5g}" in table[6]
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # another metric and goal, from the command line options
    best_max = sweep.print_summary(spec, out, metric="mc_dropout.20.ood_auroc")
    assert [r["mean"] for r in best_max] == sorted(r["mean"] for r in best_max)   # the spec's goal: min
    with pytest.raises(ConfigError, match="not in the results; available"):
        sweep.print_summary(spec, out, metric="mc_dropout.20.nope")
    with pytest.raises(ConfigError, match="no results yet"):
        sweep.print_summary(spec, tmp_path / "empty")
