"""Benchmark: training time of the ring-on-peg deep ensemble (20 members in ONE jitted ``arj.uq.make_train``
call; ``train.members`` of the config: "map" = one after the other, the default, or "vmap") on rendered
ring-on-peg images. ``--members-mode`` overrides the config's; ``both`` times map and vmap in one run.

``--method mc_dropout`` / ``mimo``: the same for the study's single networks (3.0 M parameters at the thesis'
size): ``--members`` independent trainings of that net (training seeds) in ONE jitted call, one after the
other (``lax.map``, "map") or batched (``jax.vmap`` over the keys, "vmap"); the baseline is the net's trainer
called once per seed, which is what ``arj run ringpeg seeds=N`` does.

Default: the small CPU config (``configs/ringpeg.toml`` sizes: 32 x 32 images, 1,000 training images, members of
the small CNN), ``--epochs 3``. ``--thesis-size``: ``configs/ringpeg_thesis.toml`` (128 x 128 images, 8,000
training images, 0.90 M parameters per member), for a GPU. Train seconds are medians of ``--repeats`` calls
after compilation (compile_s: lowering + compiling, with the persistent compilation cache on). Baseline in the
same run: the same single-network trainer jitted once and called once per member, ``--baseline-
members`` members (default: all), timed once after a warm-up call, scaled to the ensemble size.

Prints one JSON object last: device_kind, members, params_per_member, images, image_size, epochs, train_s,
compile_s, per_epoch_s, images_per_s (member-images per second), baseline, machine load.

    python benchmarks/ringpeg_train.py [--thesis-size] [--epochs 3] [--members 20] [--repeats 2]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--thesis-size", action="store_true", help="128 x 128, 8,000 images, 0.9 M-parameter members")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--members", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--members-mode", choices=("map", "vmap", "both"), default=None, help="override train.members")
    ap.add_argument("--method", choices=("deep_ensemble", "mc_dropout", "mimo"), default="deep_ensemble",
                    help="DE: its members; mc_dropout / mimo: --members trainings (seeds) of the one net")
    ap.add_argument("--unroll", type=int, default=None, help="override train.unroll (lax.scan unroll factor)")
    ap.add_argument("--baseline-members", type=int, default=None, help="members timed sequentially (default all)")
    args = ap.parse_args()

    from arj.jaxcache import enable_compilation_cache
    enable_compilation_cache()
    from arj import config as cfglib
    from arj import uq
    from arj.nn import hashrng
    from arj.experiments import _ringpeg_data as D
    from arj.experiments import ringpeg

    cfg_file = ROOT / "configs" / ("ringpeg_thesis.toml" if args.thesis_size else "ringpeg.toml")
    cfg = cfglib.load_config(ringpeg.RingpegConfig, cfg_file,
                             [f"train.epochs={args.epochs}", f"deep_ensemble.members={args.members}"]
                             + ([f"train.members={args.members_mode}"] if args.members_mode in ("map", "vmap")
                                else [])
                             + ([f"train.unroll={args.unroll}"] if args.unroll else []))
    d = cfg.data
    load_before = os.getloadavg()

    # training images: one batched render call
    t0 = time.perf_counter()
    scenes = D.build_scenes(d.image_size, d.supersample, d.smor_objects, d.distractor_seed, d.cam_offset)
    off = D.sample_offsets(jax.random.key(cfg.seed), d.n_train, d.train_half_range, d.yaw_range_deg)
    images = jax.block_until_ready(D.render_images(scenes.clean, D.gripper_poses(off, d.train_z), None,
                                                   supersample=d.supersample, chunk=d.render_chunk,
                                                   batch=d.render_batch))
    render_s = time.perf_counter() - t0
    labels = jnp.asarray(np.asarray(D.labels_from_offsets(off)) / ringpeg.label_scale(cfg))
    print(f"rendered {d.n_train} images {images.shape[1:]} in {render_s:.1f} s", file=sys.stderr, flush=True)

    name = args.method
    method, net = ringpeg.method_for(cfg, name), ringpeg.net_for(cfg, name)
    settings = ringpeg.settings_for(cfg)
    hyper = ringpeg.hyper_for(cfg, name)
    data = uq.Data(images, labels)
    key = jnp.asarray([0, cfg.seed], jnp.uint32)
    modes = ("map", "vmap") if args.members_mode == "both" else (settings.members,)

    def ensemble(mode):
        """train(key, data, hyper) of ``args.members`` networks in one program, members run as ``mode``."""
        s = dataclasses.replace(settings, members=mode)
        if name == "deep_ensemble":
            return uq.make_train(method, net, s)
        single = uq.make_train(method, net, s)

        def train(k, d, h):
            keys = hashrng.split(hashrng.as_key(k), args.members)
            if mode == "map":
                return jax.lax.map(lambda kk: single(kk, d, h), keys)
            return jax.vmap(single, in_axes=(0, None, None))(keys, d, h)
        return train

    per_mode = {}
    for mode in modes:
        t0 = time.perf_counter()
        fn = jax.jit(ensemble(mode)).lower(key, data, hyper).compile()
        c_s = time.perf_counter() - t0
        jax.block_until_ready(fn(key, data, hyper))          # warm-up call
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            params, met = jax.block_until_ready(fn(key, data, hyper))
            times.append(time.perf_counter() - t0)
            print(f"{name} x {args.members} ({mode}): train {times[-1]:.2f} s", file=sys.stderr, flush=True)
        per_mode[mode] = {"train_s": round(statistics.median(times), 3), "train_s_runs": [round(t, 3) for t in times],
                          "compile_s": round(c_s, 3)}
        loss = np.asarray(met["loss"])
        del params, fn
    train_s, compile_s = per_mode[modes[0]]["train_s"], per_mode[modes[0]]["compile_s"]

    # baseline: one network's trainer, called once per member
    one_method = uq.deep_ensemble(1, head=method.head, loss=method.loss) if name == "deep_ensemble" else method
    one = uq.make_train(one_method, net, settings)
    f1 = jax.jit(one).lower(key, data, hyper).compile()
    jax.block_until_ready(f1(key, data, hyper))
    nb = int(args.baseline_members or args.members)
    t0 = time.perf_counter()
    for m in range(nb):
        jax.block_until_ready(f1(jnp.asarray([1, m], jnp.uint32), data, hyper))
    seq_s = (time.perf_counter() - t0) * args.members / nb

    params_per_member = ringpeg.params_per_network(cfg, name)
    out = {
        "benchmark": "ringpeg_train",
        "method": name,
        "device_kind": jax.devices()[0].device_kind,
        "backend": jax.default_backend(),
        "thesis_size": bool(args.thesis_size),
        "members": args.members,
        "params_per_member": params_per_member,
        "images": int(d.n_train),
        "image_size": int(d.image_size),
        "epochs": args.epochs,
        "batch_size": cfg.train.batch_size,
        "train_s": round(train_s, 3),
        "train_s_runs": per_mode[modes[0]]["train_s_runs"],
        "compile_s": round(compile_s, 3),
        "per_epoch_s": round(train_s / args.epochs, 3),
        "member_images_per_s": round(args.members * d.n_train * args.epochs / train_s, 1),
        "render_s": round(render_s, 2),
        "final_train_loss_mean": float(loss[..., -1].mean()),
        "baseline": {"what": f"same network's trainer jitted once, called once per member ({nb} timed, scaled "
                             f"to {args.members})", "seq_train_s": round(seq_s, 3),
                     "speedup_vs_separate": round(seq_s / train_s, 2)},
        "members_mode": modes[0],
        "unroll": cfg.train.unroll,
        "modes": per_mode,
        "machine": {"cpus": os.cpu_count(), "loadavg_before": [round(x, 2) for x in load_before],
                    "loadavg_after": [round(x, 2) for x in os.getloadavg()], "jax": jax.__version__},
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
