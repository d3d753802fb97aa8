"""Benchmark: a sweep as ONE vmapped, sharded call per group against running its runs one by one.

    python benchmarks/sweep.py                       # the example sweep sweeps/uq1d_lr_seeds.toml (128 runs)
    python benchmarks/sweep.py --seeds 64            # scale it up (e.g. on GPUs)
    python benchmarks/sweep.py --devices 1           # only the first K devices (compare 1 GPU vs all)
    python benchmarks/sweep.py --cpu-devices 2       # on CPU: split the host into N devices (default: cores)
    python benchmarks/sweep.py --quick               # tiny, for tests
    arj bench sweep [same arguments]

Measured, in one process, on the same runs (train + evaluate + metrics, everything a sweep does per run):

* ``vmapped_s``: ``arj.sweep.train_runs`` for every group (one jitted vmapped call per (method, size),
  run axis sharded over the devices), compiled beforehand; median of ``--repeats``.
* ``sequential_s``: the runs one by one, each through the study's adapter on its own
  (``train_group(run_config, [seed], traced)``), as a loop over configs would do (each run builds and jits
  its own functions; compiled programs come from JAX's persistent cache after the warm-up). ``--sequential
  K`` times only the first K runs and scales up (reported).
* ``sequential_compiled_s``: the strongest one-by-one baseline: one trainer per group compiled for ONE run
  and reused for every run (no retracing); all runs.

``speedup = sequential_s / vmapped_s`` and ``speedup_compiled = sequential_compiled_s / vmapped_s``.
Prints one JSON object as its last line.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _load():
    try:
        return os.getloadavg()
    except OSError:
        return (float("nan"),) * 3


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spec", default=str(REPO / "sweeps" / "uq1d_lr_seeds.toml"), help="sweep spec TOML")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per point (default: the spec's)")
    ap.add_argument("--devices", type=int, default=None, help="use only the first K devices (default: all)")
    ap.add_argument("--cpu-devices", type=int, default=None,
                    help="on CPU, split the host into N devices (default: the number of cores)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats of the vmapped sweep (median)")
    ap.add_argument("--sequential", type=int, default=None, metavar="K",
                    help="time only the first K runs of the one-by-one baseline and scale up (default: all)")
    ap.add_argument("--quick", action="store_true", help="tiny sweep (2 seeds, 2 epochs) for tests")
    ap.add_argument("overrides", nargs="*", metavar="key=value", help="extra overrides for every run")
    args = ap.parse_args(argv)

    from arj import sweep

    try:
        sweep.use_cpu_devices(args.cpu_devices or os.cpu_count() or 1)
    except Exception:
        if args.cpu_devices is not None:     # asked for explicitly, but JAX already runs with another count
            raise
    import jax
    import numpy as np

    from arj.jaxcache import enable_compilation_cache

    enable_compilation_cache()
    overrides = list(args.overrides)
    seeds = args.seeds
    if args.quick:
        overrides = ["train.epochs=2", "data.test_points=20", "mc_dropout.passes=4", *overrides]
        seeds = seeds or 2
        if args.sequential is None:
            args.sequential = 4
    spec = sweep.load_spec(args.spec, seeds, overrides)
    adapter = sweep.adapter_for(spec.study)
    runs = sweep.expand_runs(spec)
    groups = sweep.group_runs(runs, adapter.traced_keys)
    mesh = sweep.make_mesh(args.devices)
    n_dev = int(mesh.devices.size)
    put = sweep.shard_runs(mesh)
    load_before = _load()

    # vmapped: one trainer per group, compiled by a warm-up call, then timed
    trainers = [sweep._trainer(adapter, g[0].config) for g in groups]
    t0 = time.perf_counter()
    ref = [sweep.train_runs(spec, g, adapter, put, n_dev, tr) for g, tr in zip(groups, trainers)]
    warm_vmapped_s = time.perf_counter() - t0
    times = []
    for _ in range(max(args.repeats, 1)):
        t0 = time.perf_counter()
        for g, tr in zip(groups, trainers):
            sweep.train_runs(spec, g, adapter, put, n_dev, tr)
        times.append(time.perf_counter() - t0)
    vmapped_s = statistics.median(times)

    one = sweep.shard_runs(sweep.make_mesh(mesh.devices.flat[:1].tolist()))

    # sequential, compiled once per group for one run and reused
    seq_trainers = [sweep._trainer(adapter, g[0].config) for g in groups]
    for g, tr in zip(groups, seq_trainers):
        sweep.train_runs(spec, g[:1], adapter, one, 1, tr)            # compile for R = 1
    t0 = time.perf_counter()
    seq_metrics = []
    for g, tr in zip(groups, seq_trainers):
        for r in g:
            seq_metrics += sweep.train_runs(spec, [r], adapter, one, 1, tr)
    sequential_compiled_s = time.perf_counter() - t0

    # sequential, each run on its own through the adapter (new functions per run, as a loop over configs)
    order = [r for g in groups for r in g]
    k = len(order) if args.sequential is None else max(1, min(args.sequential, len(order)))
    sweep.train_runs(spec, order[:1], adapter, one, 1, None)            # warm the persistent cache
    t0 = time.perf_counter()
    for r in order[:k]:
        sweep.train_runs(spec, [r], adapter, one, 1, None)
    sequential_s = (time.perf_counter() - t0) * len(order) / k

    # the one-by-one runs must give the vmapped numbers (seed for seed)
    flat_ref = [m for g in ref for m in g]
    diffs = []
    for a, b in zip(flat_ref, seq_metrics):
        for name, by_size in a.items():
            for size, m in by_size.items():
                x, y = m["all"]["nll"], b[name][size]["all"]["nll"]
                if math.isnan(x) and math.isnan(y):      # the same diverged run on both paths
                    continue
                diffs.append(abs(x - y) / max(abs(x), 1e-12) if math.isfinite(x - y) else math.inf)
    load_after = _load()
    out = {
        "benchmark": "sweep", "spec": str(Path(args.spec).name), "runs": len(runs), "groups": len(groups),
        "group_sizes": [len(g) for g in groups], "seeds": len(spec.seeds), "devices": n_dev,
        "platform": jax.default_backend(), "device_kind": str(mesh.devices.flat[0].device_kind),
        "vmapped_s": vmapped_s, "vmapped_first_call_s": warm_vmapped_s, "sequential_s": sequential_s,
        "sequential_timed_runs": k, "sequential_compiled_s": sequential_compiled_s,
        "speedup": sequential_s / vmapped_s, "speedup_compiled": sequential_compiled_s / vmapped_s,
        "models_per_s": len(runs) / vmapped_s, "models_per_s_sequential_compiled": len(runs) / sequential_compiled_s,
        "max_rel_diff_vmapped_vs_sequential_nll": float(np.max(diffs)) if diffs else None,
        "repeats": times, "load_avg_before": load_before, "load_avg_after": load_after,
        "cpu_count": os.cpu_count(), "overrides": overrides,
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
