"""Benchmark: training time of C2F (approach + last-inch networks) on its 2,500 samples (thesis 5.2.4).

Collects the C2F data set of one object (default the mug reach bottleneck, 320 x 180 wrist camera resized to
64 x 64, randomised lighting) once, then trains the two networks

* as two members of one ``lax.scan`` program, vmapped (``members="vmap"``) and mapped one after the other
  inside the program (``members="map"``; what ``"auto"`` picks on every backend), and
* the baseline in the same run: the same two networks trained in two separate single-network runs,

``--repeats`` times each; medians after ahead-of-time compilation (``compile_s`` reported separately).
Runs unchanged on CPU and GPU (``JAX_PLATFORMS`` picks the device). Prints one JSON object last.

    python benchmarks/c2f_train.py [--samples 2500] [--epochs 30] [--repeats 3] [--object mug]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time

from arj.jaxcache import enable_compilation_cache

enable_compilation_cache()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from arj import sim  # noqa: E402
from arj.baselines import c2f  # noqa: E402
from arj.baselines import common as C  # noqa: E402
from arj.imitation.live import LiveConfig, record_demo  # noqa: E402


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=2500)
    p.add_argument("--epochs", type=int, default=C.TrainConfig().epochs)
    p.add_argument("--batch-size", type=int, default=C.TrainConfig().batch_size)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--object", default="mug")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=180)
    a = p.parse_args(argv)
    load0 = os.getloadavg()
    scene = sim.make_scene(a.object, gripper=sim.GripperConfig(width=a.width, height=a.height))
    task = "reach" if a.object in sim.REACH_OBJECTS else a.object
    demo, _ = record_demo(scene, task, LiveConfig())
    tcfg = C.TrainConfig(epochs=a.epochs, batch_size=a.batch_size, chunks=1)
    cfg = c2f.C2FSettings(samples=a.samples, train=tcfg)
    t0 = time.perf_counter()
    data = c2f.collect(scene, jax.random.PRNGKey(0), a.samples, demo.X_demo_start, cfg, progress=True)
    jax.block_until_ready(data.last_obs)
    collect_s = time.perf_counter() - t0
    na, nl = c2f.split_sizes(a.samples, cfg.last_inch_fraction)
    x = np.concatenate([np.asarray(data.approach_obs), np.asarray(data.last_obs)])
    y = np.concatenate([np.asarray(data.approach_y), np.asarray(data.last_y)])
    vm, mp, seq, comp, mp_comp, seq_comp, losses = [], [], [], [], [], [], None
    for r in range(a.repeats):
        key = jax.random.PRNGKey(100 + r)
        for mode, t_list, c_list in (("vmap", vm, comp), ("map", mp, mp_comp)):
            tc = dataclasses.replace(tcfg, members=mode)
            reg, info = C.train_regressors(key, x, y, [na, nl], tc, cfg.net, offsets=[0, na])
            jax.block_until_ready(reg.params)
            t_list.append(info["train_s"])
            c_list.append(info["compile_s"])
        losses = (info["loss_first"].tolist(), info["loss_last"].tolist())
        s_train = s_comp = 0.0
        for n, off in ((na, 0), (nl, na)):  # baseline: one network after the other
            _, inf1 = C.train_regressors(key, x, y, [n], tcfg, cfg.net, offsets=[off])
            s_train += inf1["train_s"]
            s_comp += inf1["compile_s"]
        seq.append(s_train)
        seq_comp.append(s_comp)
        print(f"repeat {r}: vmapped {vm[-1]:.2f} s, mapped {mp[-1]:.2f} s, separate runs {seq[-1]:.2f} s",
              file=sys.stderr)
    dev = jax.devices()[0]
    steps = info["steps"].tolist()
    res = {
        "benchmark": "c2f_train", "device": dev.device_kind, "platform": dev.platform,
        "samples": a.samples, "approach_samples": na, "last_inch_samples": nl, "epochs": a.epochs,
        "batch_size": a.batch_size, "steps": steps, "net": {"channels": list(cfg.net.channels),
                                                            "fc": list(cfg.net.fc)},
        "camera": [a.width, a.height], "object": a.object, "repeats": a.repeats,
        "auto_mode": "map",
        "train_s": statistics.median(mp),
        "compile_s": statistics.median(mp_comp),
        "vmap_train_s": statistics.median(vm), "vmap_compile_s": statistics.median(comp),
        "map_train_s": statistics.median(mp), "map_compile_s": statistics.median(mp_comp),
        "separate_train_s": statistics.median(seq), "separate_compile_s": statistics.median(seq_comp),
        "speedup_vmap_vs_separate": statistics.median(seq) / statistics.median(vm),
        "speedup_map_vs_separate": statistics.median(seq) / statistics.median(mp),
        "samples_per_s_auto": float(sum(steps) * a.batch_size / statistics.median(mp)),
        "collect_s": collect_s, "collect_images_per_s": a.samples / collect_s,
        "loss_first": losses[0], "loss_last": losses[1],
        "loadavg_before": [round(v, 2) for v in load0], "loadavg_after": [round(v, 2) for v in os.getloadavg()],
    }
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
