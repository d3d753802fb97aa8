"""Env-steps/s of the gripper-plus-mug scene: arj.sim (mjx.step, vmapped, lax.scan) vs MuJoCo C in a loop.

One env-step = one control period (0.05 s = 10 physics substeps of 5 ms) of ``arj.sim.gripper.step``: the
velocity action is integrated into joint targets, which ramp over the substeps, each an ``mjx.step``.
The baseline runs ``mujoco.mj_step`` 10 times per env-step in a Python loop over the same model (ctrl set
once per env-step), env after env, in the same process; its env-steps/s is the same at every batch size.
Batches are vmapped in chunks of at most ``arj.sim.physics.max_vmap()`` scenes (``lax.map`` over chunks): 128
on CPU, where XLA hung executing a single 255- or 256-wide vmapped step on the 2-core machine; 8192 on a GPU. Times are medians
over ``--repeats`` calls of a ``--horizon``-step rollout, after compilation (reported
separately as ``compile_s``: the first call's wall time minus one steady call; with the persistent
compilation cache warm this is the cache load time). Prints one JSON object last.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from arj.jaxcache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import arj.sim as sim  # noqa: E402


def _load():
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def bench_mjx(scene, batch, horizon, repeats):
    poses = sim.sample_live_poses(jax.random.PRNGKey(0), batch, "mug")
    data = sim.live_data(scene, poses)
    t = jnp.arange(horizon, dtype=jnp.float32)[:, None]
    acts = jnp.concatenate([0.03 * jnp.sin(t + jnp.arange(3.0)), 0.2 * jnp.cos(t + jnp.arange(3.0)),
                            jnp.zeros((horizon, 1))], -1)
    acts = jnp.broadcast_to(acts, (batch, horizon, 7))
    def roll(d, a):  # jitted, vmapped in chunks of <= MAX_VMAP scenes (see arj.sim.physics)
        return sim.batched_rollout(scene, d, a)[0]

    t0 = time.perf_counter()
    out = roll(data, acts)
    jax.block_until_ready(out.qpos)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = roll(data, acts)
        jax.block_until_ready(out.qpos)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    assert np.all(np.isfinite(np.asarray(out.qpos)))
    return {"batch": batch, "horizon": horizon, "s_per_call": med, "env_steps_per_s": batch * horizon / med,
            "compile_s": max(first - med, 0.0)}


def bench_c(scene, n_env_steps):
    m = scene.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(scene.data0.qpos)
    d.ctrl[:] = np.asarray(scene.data0.ctrl)
    n_sub = scene.info.gripper.config.n_substeps
    mujoco.mj_forward(m, d)
    for _ in range(20):  # warm-up
        mujoco.mj_step(m, d)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        for k in range(n_env_steps):
            d.ctrl[:3] = d.qpos[list(scene.info.ids.arm_qpos[:3])] + 0.001 * np.sin(k)
            for _ in range(n_sub):
                mujoco.mj_step(m, d)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"env_steps_per_s": n_env_steps / med, "s_per_env_step": med / n_env_steps}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--batches", default="1,16,256")
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--c-steps", type=int, default=200)
    args = p.parse_args(argv)
    load0 = _load()
    t0 = time.perf_counter()
    scene = sim.make_scene("mug")
    build_s = time.perf_counter() - t0
    c = bench_c(scene, args.c_steps)
    cases = []
    for b in (int(v) for v in args.batches.split(",")):
        r = bench_mjx(scene, b, args.horizon, args.repeats)
        r["ratio_vs_c"] = r["env_steps_per_s"] / c["env_steps_per_s"]
        cases.append(r)
        print(f"batch {b:4d}: {r['env_steps_per_s']:10.1f} env-steps/s (C loop {c['env_steps_per_s']:.1f}), "
              f"compile {r['compile_s']:.1f} s", flush=True)
    result = {
        "benchmark": "physics_step", "scene": "mug", "device": jax.devices()[0].platform,
        "control_dt_s": scene.info.gripper.config.control_dt, "substeps": scene.info.gripper.config.n_substeps,
        "nq": int(scene.mj_model.nq), "ngeom": int(scene.mj_model.ngeom), "scene_build_s": build_s,
        "c_env_steps_per_s": c["env_steps_per_s"], "max_vmap_chunk": sim.physics.max_vmap(), "cases": cases,
        "load_avg_1min_before": load0, "load_avg_1min_after": _load(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
