"""Benchmark: train the full 1D uncertainty study (3 methods x 3 sizes x 5 seeds, thesis settings: 2 x 50
ReLU MLP, Adam lr 1e-2, batch 5, 40 epochs; DE 5 members, MC-dropout p = 0.2, MIMO 5 heads).

Each (method, size) is ONE jitted ``vmap`` over the 5 seeds of the single ``lax.scan`` training loop (deep
ensembles vmap over their members inside). Cold compilation is measured with an empty temporary
compilation cache. Train seconds are medians of ``--repeats`` calls after compilation. Baseline in the same
run: the same jitted trainer called once per seed (no vmap over seeds) at N = 160.

Prints one JSON object last: total_train_s, models_trained (method x size x seed; a 5-member ensemble is one
model), networks_trained, models_per_s, compile_s, train_s[method][size], compile_s_per[method][size],
baseline, and the machine load.

    python benchmarks/uq_train.py [--repeats 3] [--seeds 5]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--unroll", type=int, default=1)
    args = ap.parse_args()

    from arj.jaxcache import enable_compilation_cache
    cache = tempfile.mkdtemp(prefix="arj_uq_bench_cache_")
    enable_compilation_cache(cache)   # empty: every compile below is cold

    from arj import config as cfglib
    from arj.experiments import uq1d

    cfg = cfglib.load_config(uq1d.Uq1dConfig, None, [f"seeds={args.seeds}", "figures=false",
                                                     f"train.unroll={args.unroll}"])
    seeds = list(range(cfg.seeds))
    load_before = os.getloadavg()
    compile_s, train_s, loss = {}, {}, {}
    total_compile = 0.0
    for size in cfg.data.sizes:
        data = uq1d.make_datasets(cfg, size, seeds)
        keys = uq1d.train_keys(cfg, size, seeds)
        for name in cfg.methods:
            train, hyper = uq1d.build_train(cfg, name)
            hypers = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (len(seeds),)), hyper)
            t0 = time.perf_counter()
            fn = jax.jit(jax.vmap(train)).lower(keys, data, hypers).compile()
            c = time.perf_counter() - t0
            total_compile += c
            jax.block_until_ready(fn(keys, data, hypers))  # warm-up call
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                params, met = jax.block_until_ready(fn(keys, data, hypers))
                times.append(time.perf_counter() - t0)
            compile_s.setdefault(name, {})[str(size)] = round(c, 3)
            train_s.setdefault(name, {})[str(size)] = round(statistics.median(times), 4)
            loss.setdefault(name, {})[str(size)] = float(jnp.mean(met["loss"][..., -1]))
            print(f"{name:>14} N={size:>5}: compile {c:6.2f} s, train {statistics.median(times):6.3f} s "
                  f"(runs {', '.join(f'{t:.3f}' for t in times)})", file=sys.stderr, flush=True)

    # baseline: the same trainer jitted for ONE seed, called once per seed (N = 160)
    size = 160 if 160 in cfg.data.sizes else cfg.data.sizes[0]
    data = uq1d.make_datasets(cfg, size, seeds)
    keys = uq1d.train_keys(cfg, size, seeds)
    base = {}
    for name in cfg.methods:
        train, hyper = uq1d.build_train(cfg, name)
        f1 = jax.jit(train).lower(keys[0], uq1d.uq.Data(data.x[0], data.y[0]), hyper).compile()
        jax.block_until_ready(f1(keys[0], uq1d.uq.Data(data.x[0], data.y[0]), hyper))
        t0 = time.perf_counter()
        for s in range(len(seeds)):
            jax.block_until_ready(f1(keys[s], uq1d.uq.Data(data.x[s], data.y[s]), hyper))
        base[name] = round(time.perf_counter() - t0, 4)
    base_total = sum(base.values())
    vm_total = sum(train_s[n][str(size)] for n in cfg.methods)

    total_train = sum(v for d in train_s.values() for v in d.values())
    models = len(cfg.methods) * len(cfg.data.sizes) * len(seeds)
    nets_per = {"deep_ensemble": cfg.deep_ensemble.members, "mc_dropout": 1, "mimo": 1}
    networks = sum(nets_per[n] for n in cfg.methods) * len(cfg.data.sizes) * len(seeds)
    out = {
        "benchmark": "uq_train",
        "total_train_s": round(total_train, 3),
        "models_trained": models,
        "networks_trained": networks,
        "models_per_s": round(models / total_train, 2),
        "compile_s": round(total_compile, 2),
        "train_s": train_s,
        "compile_s_per": compile_s,
        "final_train_loss": loss,
        "baseline": {"what": f"same jitted trainer called once per seed, N={size}", "seq_train_s": base,
                     "seq_total_s": round(base_total, 3), "vmapped_total_s": round(vm_total, 3),
                     "vmap_speedup": round(base_total / vm_total, 2)},
        "targets": {"total_train_s_max": 8.0, "compile_s_max": 20.0,
                    "met": bool(total_train <= 8.0 and total_compile <= 20.0)},
        "settings": {"seeds": len(seeds), "sizes": list(cfg.data.sizes), "epochs": cfg.train.epochs,
                     "batch_size": cfg.train.batch_size, "repeats": args.repeats, "unroll": args.unroll},
        "machine": {"cpus": os.cpu_count(), "loadavg_before": [round(x, 2) for x in load_before],
                    "loadavg_after": [round(x, 2) for x in os.getloadavg()], "jax": jax.__version__,
                    "backend": jax.default_backend()},
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
