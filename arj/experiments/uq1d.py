"""Layer 4: the 1D uncertainty study of thesis Section 4.2.1 (Figures 4.4-4.6).

y = x^3 + eps, eps ~ N(0, 3^2), training x ~ U[-4, 4] with N in {20, 160, 1280}; an MLP of 2 x 50 ReLU
units as a deep ensemble (5 members, Gaussian NLL with a log-variance head), MC-dropout (p = 0.2 after
every hidden layer, 20 test passes, squared error) and MIMO (5 heads, squared error), as the thesis
author's code; Adam, lr 1e-2, batch 5, 40 epochs; several seeds. Test grid x in [-7, 7] (100 points),
in-distribution |x| <= 4; errors against the noiseless x^3 (and, in the ``noisy`` block, against one noisy
draw of the test targets).

Entry points:
* ``run(config, out_dir=None, progress=True) -> dict`` trains everything and writes ``results.json``,
  ``config.toml`` and the PNG figures to ``out_dir``.
* For a sweep launcher: ``build_train(config, method) -> (train, hyper)`` gives the pure
  ``train(key, data, hyper) -> (params, metrics)`` of ``arj.uq.make_train`` and the config's default
  ``Hyper``; ``make_datasets(config, size, seeds)`` the stacked training sets, ``train_keys(config, size,
  seeds)`` the keys, and ``evaluate(config, method, params, hypers, keys)`` scores a batch of trained runs.
  So ``jax.jit(jax.vmap(train))(keys, data, hypers)`` trains many (seed, lr, dropout rate, ...) runs at once.
* ``python -m arj.experiments.uq1d [--config FILE] [--out DIR] [key=value ...]``.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from arj import config as cfglib
from arj import nn, parallel, uq
from arj.progress import status
from arj.experiments._main import prepare_out_dir
from arj.config import field
from arj.io import atomic_write_json
from arj.nn import hashrng

__all__ = ["DataConfig", "ModelConfig", "TrainConfig", "DeepEnsembleConfig", "McDropoutConfig", "MimoConfig",
           "Uq1dConfig", "METHODS", "method_for", "net_for", "settings_for", "hyper_for", "build_train",
           "make_dataset", "make_datasets", "train_keys", "test_grid", "predict_batch", "evaluate",
           "aggregate", "run", "main", "TRACED_KEYS", "train_group", "make_group_trainer", "predictor",
           "SWEEP_ADAPTER"]

METHODS = ("deep_ensemble", "mc_dropout", "mimo")
LABELS = {"deep_ensemble": "DE", "mc_dropout": "MC-dropout", "mimo": "MIMO"}


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Training and test data: x ~ U[x_low, x_high], y = x^3 + N(0, noise_std^2); test grid
    linspace(test_low, test_high, test_points); in-distribution = x_low <= x <= x_high."""
    sizes: tuple[int, ...] = field((20, 160, 1280), ge=1, help="training-set sizes")
    x_low: float = field(-4.0)
    x_high: float = field(4.0)
    noise_std: float = field(3.0, gt=0.0)
    test_low: float = field(-7.0)
    test_high: float = field(7.0)
    test_points: int = field(100, ge=4)

    def __post_init__(self):
        if not self.x_low < self.x_high:
            raise ValueError(f"x_low/x_high: expected x_low < x_high, got {self.x_low}, {self.x_high}")
        if not self.test_low < self.test_high:
            raise ValueError(f"test_low/test_high: expected test_low < test_high, got {self.test_low}, {self.test_high}")
        if len(self.sizes) < 1:
            raise ValueError("sizes: expected at least one training-set size")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The base MLP: hidden widths, activation, initialiser (``"torch"`` = PyTorch's nn.Linear default)."""
    hidden: tuple[int, ...] = field((50, 50), ge=1)
    activation: str = field("relu", choices=("relu", "tanh", "gelu", "elu", "silu", "leaky_relu", "softplus"))
    init: str = field("torch", choices=("torch", "he_normal", "he_uniform", "glorot_normal", "glorot_uniform",
                                        "lecun_normal"))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation (shared by the three methods). ``clip_norm`` 0 = off; ``beta`` is used by beta-NLL."""
    optimizer: str = field("adam", choices=("adam", "adamw", "sgd"))
    lr: float = field(1e-2, gt=0.0)
    batch_size: int = field(5, ge=1)
    epochs: int = field(40, ge=1)
    weight_decay: float = field(0.0, ge=0.0)
    clip_norm: float = field(0.0, ge=0.0)
    schedule: str = field("constant", choices=("constant", "cosine", "warmup", "warmup_cosine"))
    warmup_steps: int = field(0, ge=0)
    beta: float = field(0.5, ge=0.0, le=1.0)
    unroll: int = field(1, ge=1, help="lax.scan unroll factor")


@dataclasses.dataclass(frozen=True)
class DeepEnsembleConfig:
    members: int = field(5, ge=1)
    head: str = field("logvar", choices=("logvar", "softplus"))
    loss: str = field("nll", choices=("nll", "beta_nll"))
    var_floor: float = field(1e-6, ge=0.0)


def _check_loss_head(cfg) -> None:
    """'mse' goes with no variance head, 'nll' / 'beta_nll' with one; ValueError otherwise."""
    if (cfg.loss == "mse") != (cfg.head == "none"):
        raise ValueError(f"loss/head: 'mse' goes with head='none' and 'nll'/'beta_nll' with a variance head, "
                         f"got loss={cfg.loss!r}, head={cfg.head!r}")


@dataclasses.dataclass(frozen=True)
class McDropoutConfig:
    rate: float = field(0.2, ge=0.0, lt=1.0, help="drop probability after every hidden layer")
    passes: int = field(20, ge=1)
    head: str = field("none", choices=("none", "logvar", "softplus"))
    loss: str = field("mse", choices=("mse", "nll", "beta_nll"))
    obs_noise_var: float = field(0.0, ge=0.0, help="constant noise variance added at prediction")
    var_floor: float = field(1e-6, ge=0.0)

    def __post_init__(self):
        _check_loss_head(self)


@dataclasses.dataclass(frozen=True)
class MimoConfig:
    heads: int = field(5, ge=1)
    head: str = field("none", choices=("none", "logvar", "softplus"))
    loss: str = field("mse", choices=("mse", "nll", "beta_nll"))
    input_repetition: float = field(0.0, ge=0.0, le=1.0)
    batch_repetitions: int = field(1, ge=1)
    var_floor: float = field(1e-6, ge=0.0)

    def __post_init__(self):
        _check_loss_head(self)


@dataclasses.dataclass(frozen=True)
class Uq1dConfig:
    """The whole 1D study. ``seed`` is the base seed; seeds ``seed .. seed + seeds - 1`` are trained."""
    methods: tuple[str, ...] = field(METHODS, choices=METHODS)
    seeds: int = field(5, ge=1)
    seed: int = field(0, ge=0)
    figures: bool = field(True)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    deep_ensemble: DeepEnsembleConfig = field(default_factory=DeepEnsembleConfig)
    mc_dropout: McDropoutConfig = field(default_factory=McDropoutConfig)
    mimo: MimoConfig = field(default_factory=MimoConfig)

    def __post_init__(self):
        if len(self.methods) < 1 or len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods: expected distinct names from {METHODS}, got {self.methods}")
        if min(self.data.sizes) < self.train.batch_size:
            raise ValueError(f"data.sizes: every size must be >= train.batch_size={self.train.batch_size}, "
                             f"got {self.data.sizes}")


# ----------------------------------------------------------------------------------------------- pieces

def _check_method(name):
    if name not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {name!r}")


def method_for(config: Uq1dConfig, name: str) -> uq.Method:
    """The static ``arj.uq.Method`` of ``name`` under ``config``."""
    _check_method(name)
    if name == "deep_ensemble":
        c = config.deep_ensemble
        return uq.deep_ensemble(c.members, head=c.head, loss=c.loss, var_floor=c.var_floor)
    if name == "mc_dropout":
        c = config.mc_dropout
        return uq.mc_dropout(c.passes, head=c.head, loss=c.loss, var_floor=c.var_floor, obs_noise_var=c.obs_noise_var)
    c = config.mimo
    return uq.mimo(c.heads, head=c.head, loss=c.loss, var_floor=c.var_floor, batch_repetitions=c.batch_repetitions)


def net_for(config: Uq1dConfig, name: str) -> nn.Layer:
    """The MLP of ``name``: ``[B, heads] -> [B, method.net_outputs(1)]``; dropout layers for MC-dropout."""
    m = method_for(config, name)
    return nn.mlp(m.net_outputs(1), config.model.hidden, config.model.activation,
                  dropout=config.mc_dropout.rate if name == "mc_dropout" else None, init=config.model.init)


def settings_for(config: Uq1dConfig) -> uq.TrainSettings:
    t = config.train
    return uq.TrainSettings(epochs=t.epochs, batch_size=t.batch_size, optimizer=t.optimizer, schedule=t.schedule,
                            warmup_steps=t.warmup_steps, unroll=t.unroll)


def hyper_for(config: Uq1dConfig, name: str) -> uq.Hyper:
    """The config's numeric hyperparameters as a scalar ``arj.uq.Hyper`` (the values a sweep replaces)."""
    _check_method(name)
    t = config.train
    return uq.make_hyper(lr=t.lr, weight_decay=t.weight_decay,
                         dropout_rate=config.mc_dropout.rate if name == "mc_dropout" else 0.0, beta=t.beta,
                         input_repetition=config.mimo.input_repetition if name == "mimo" else 0.0,
                         clip_norm=t.clip_norm)


def build_train(config: Uq1dConfig, name: str):
    """``(train, hyper)``: the pure ``train(key, data, hyper) -> (params, metrics)`` for method ``name``
    (static shapes from ``config``; not jitted) and the config's default scalar ``Hyper``."""
    return uq.make_train(method_for(config, name), net_for(config, name), settings_for(config)), hyper_for(config, name)


def make_dataset(config: Uq1dConfig, size: int, seed: int) -> uq.Data:
    """Training set of ``size`` points for seed ``seed`` (NumPy, deterministic): x float32 [size, 1],
    y float32 [size, 1]. The three methods share it."""
    d = config.data
    rng = np.random.default_rng([int(config.seed), int(seed), int(size), 1])
    x = rng.uniform(d.x_low, d.x_high, size=(int(size), 1))
    y = x ** 3 + d.noise_std * rng.standard_normal((int(size), 1))
    return uq.Data(np.asarray(x, np.float32), np.asarray(y, np.float32))


def make_datasets(config: Uq1dConfig, size: int, seeds: Sequence[int]) -> uq.Data:
    """``make_dataset`` for each seed, stacked: x, y float32 [S, size, 1]."""
    ds = [make_dataset(config, size, s) for s in seeds]
    return uq.Data(jnp.asarray(np.stack([d.x for d in ds])), jnp.asarray(np.stack([d.y for d in ds])))


def train_keys(config: Uq1dConfig, size: int, seeds: Sequence[int]) -> jax.Array:
    """uint32 [S, 2] training keys, one per seed (and size)."""
    base = np.stack([np.asarray(hashrng.key(int(config.seed) * 1_000_003 + int(s))) for s in seeds])
    return jax.vmap(hashrng.fold_in, in_axes=(0, None))(jnp.asarray(base, jnp.uint32), int(size))


def test_grid(config: Uq1dConfig):
    """``(x float32 [T, 1], y_clean float64 [T], y_noisy float64 [T], is_ood bool [T])``."""
    d = config.data
    x = np.linspace(d.test_low, d.test_high, d.test_points)
    ood = (x < d.x_low) | (x > d.x_high)
    rng = np.random.default_rng([int(config.seed), 2])
    y = x ** 3
    return x[:, None].astype(np.float32), y, y + d.noise_std * rng.standard_normal(x.shape), ood


def predictor(config: Uq1dConfig, name: str):
    """The jitted, vmapped ``(params [S, ...], hypers [S], keys [S, 2], x [T, 1]) -> Prediction [S, T, 1]`` of
    ``name`` under ``config`` (build it once and reuse it: each call of ``jax.jit`` on a new function traces
    again)."""
    method, net = method_for(config, name), net_for(config, name)

    def one(p, h, k, x):
        return uq.predict(method, net, p, x, key=hashrng.fold_in(k, 7), dropout_rate=h.dropout_rate)

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None)))


def predict_batch(config: Uq1dConfig, name: str, params, hypers: uq.Hyper, keys, x):
    """Predictions of a batch of S trained runs on ``x`` [T, 1]: ``Prediction`` with fields [S, T, 1].
    ``hypers`` batched [S] (their ``dropout_rate`` is used by MC-dropout), ``keys`` [S, 2] (MC passes)."""
    return predictor(config, name)(params, hypers, keys, x)


def evaluate(config: Uq1dConfig, name: str, params, hypers: uq.Hyper, keys, predict_fn=None) -> list[dict]:
    """Score S trained runs (``params`` batched [S, ...], ``hypers`` [S], ``keys`` [S, 2]) on the test grid:
    one ``arj.uq.metrics.summary`` dict per run (against the noiseless x^3), with a ``noisy`` block (scalar
    metrics against one noisy draw of the test targets) and ``epistemic_fraction`` (mean epistemic / total
    variance). ``predict_fn``: a ``predictor(config, name)`` to reuse (default: a new one)."""
    x, y, y_noisy, ood = test_grid(config)
    predict_fn = predict_fn if predict_fn is not None else predictor(config, name)
    pred = _to_host(predict_fn(params, hypers, keys, jnp.asarray(x)))
    out = []
    for s in range(np.asarray(pred.mean).shape[0]):
        mean = np.asarray(pred.mean[s, :, 0], np.float64)
        var = np.asarray(pred.var[s, :, 0], np.float64)
        std = np.sqrt(np.maximum(var, 0.0))
        res = uq.metrics.summary(mean, std, y, ood)
        if res["finite"]:
            res["noisy"] = uq.metrics.scalar_metrics(mean, std, y_noisy)
            res["epistemic_fraction"] = float(np.mean(np.asarray(pred.epistemic[s, :, 0]) / np.maximum(var, 1e-30)))
        out.append(res)
    return out


def _to_host(tree):
    """NumPy copies of a pytree of arrays; arrays sharded over several processes (multi-host) are gathered."""
    def get(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            from jax.experimental import multihost_utils
            return np.asarray(multihost_utils.process_allgather(a, tiled=True))
        return np.asarray(a)

    return jax.tree_util.tree_map(get, tree)


def _leaves(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, prefix + k + ".")
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            yield prefix + k, float(v)


def aggregate(runs: list[dict]) -> dict:
    """Mean / std (ddof 0) / min / max over seeds of every numeric leaf, keyed by dotted path."""
    keys = {}
    for r in runs:
        for k, v in _leaves(r):
            keys.setdefault(k, []).append(v)
    return {k: {"mean": float(np.mean(v)), "std": float(np.std(v)), "min": float(np.min(v)),
                "max": float(np.max(v))} for k, v in keys.items()}


# ----------------------------------------------------------------------------------------------- run

def _progress(msg, progress):
    status("uq1d", msg, progress)


def train_all(config: Uq1dConfig, progress: bool = False):
    """Train every (method, size) over all seeds: ``{(name, size): (params, metrics, hypers, keys,
    train_s, compile_s)}``; one jitted vmapped call per (method, size)."""
    seeds = list(range(config.seeds))
    out = {}
    jobs = [(n, s) for s in config.data.sizes for n in config.methods]
    for i, (name, size) in enumerate(jobs):
        _progress(f"[{i + 1}/{len(jobs)}] training {LABELS[name]} on N={size} x {len(seeds)} seeds", progress)
        train, hyper = build_train(config, name)
        data = make_datasets(config, size, seeds)
        keys = train_keys(config, size, seeds)
        hypers = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (len(seeds),)), hyper)
        t0 = time.perf_counter()
        fn = jax.jit(jax.vmap(train)).lower(keys, data, hypers).compile()
        t1 = time.perf_counter()
        params, met = jax.block_until_ready(fn(keys, data, hypers))
        t2 = time.perf_counter()
        out[(name, size)] = (params, met, hypers, keys, t2 - t1, t1 - t0)
    return out


def run(config: Uq1dConfig | None = None, out_dir=None, progress: bool = True) -> dict:
    """Run the study; returns (and, with ``out_dir``, writes as ``results.json``) a dict with
    ``runs[method][str(size)]`` = list of per-seed metrics, ``aggregate[method][str(size)]`` = mean / std /
    min / max over seeds, ``summary`` (headline numbers), ``timing`` and ``predictions`` (seed 0 curves).
    Also writes ``config.toml`` and figures ``fig4_4_data.png``, ``fig4_5_n{size}.png`` (one per size) and
    ``fig4_6.png`` (all sizes but the first) when ``config.figures``."""
    config = config if config is not None else Uq1dConfig()
    if not isinstance(config, Uq1dConfig):
        raise ValueError(f"config: expected Uq1dConfig, got {type(config).__name__}")
    t_start = time.perf_counter()
    trained = train_all(config, progress)
    x, y, _, ood = test_grid(config)
    results = {"study": "uq1d", "config": cfglib.to_dict(config), "runs": {}, "aggregate": {}, "predictions": {},
               "timing": {"train_s": {}, "compile_s": {}},
               "test_grid": {"x": x[:, 0].tolist(), "y_true": y.tolist(), "is_ood": ood.tolist()}}
    curves = {}
    for (name, size), (params, met, hypers, keys, train_s, compile_s) in trained.items():
        _progress(f"evaluating {LABELS[name]} N={size}", progress)
        runs = evaluate(config, name, params, hypers, keys)
        for s, r in enumerate(runs):
            r["seed"] = config.seed + s
            r["final_train_loss"] = float(np.mean(np.asarray(met["loss"])[s, ..., -1]))
        results["runs"].setdefault(name, {})[str(size)] = runs
        results["aggregate"].setdefault(name, {})[str(size)] = aggregate(runs)
        results["timing"]["train_s"].setdefault(name, {})[str(size)] = train_s
        results["timing"]["compile_s"].setdefault(name, {})[str(size)] = compile_s
        p0, h0 = parallel.head_rows((params, hypers), 1)
        pred = jax.device_get(predict_batch(config, name, p0, h0, keys[:1], jnp.asarray(x)))
        mean, std = np.asarray(pred.mean[0, :, 0]), np.sqrt(np.asarray(pred.var[0, :, 0]))
        curves[(name, size)] = (mean, std)
        results["predictions"].setdefault(name, {})[str(size)] = {"mean": mean.tolist(), "std": std.tolist()}
    results["summary"] = _headline(results, config)
    results["timing"]["total_s"] = time.perf_counter() - t_start
    if out_dir is not None:
        out = prepare_out_dir(config, out_dir)
        if config.figures:
            try:
                import matplotlib  # noqa: F401  (optional: pip install 'arj[plot]')
            except ImportError:
                print("uq1d: warning: matplotlib is not installed, figures skipped (pip install 'arj[plot]')",
                      file=sys.stderr)
                results["figures"] = []
            else:
                _progress("drawing figures", progress)
                results["figures"] = _figures(config, curves, out)
        atomic_write_json(out / "results.json", results)
    _progress(f"done in {time.perf_counter() - t_start:.1f} s\n", progress)
    return results


def _headline(results, config) -> dict:
    """Per method and size: mean over seeds of the key numbers, and which method is best on each."""
    keys = ("fit_id.r2", "fit_ood.r2", "ood_auroc", "std_ratio_ood_id", "all.nll", "ood.nll", "all.miscal_area",
            "ood.miscal_area", "id.rmse", "ood.rmse", "all.crps", "ood.coverage_95", "id.coverage_95")
    table = {}
    for name, by_size in results["aggregate"].items():
        for size, agg in by_size.items():
            table.setdefault(str(size), {})[name] = {k: agg[k]["mean"] for k in keys if k in agg}
    best = {}
    lower = {"all.nll", "ood.nll", "all.miscal_area", "ood.miscal_area", "id.rmse", "ood.rmse", "all.crps"}
    for size, row in table.items():
        for k in keys:
            vals = {n: v[k] for n, v in row.items() if k in v and math.isfinite(v[k])}
            if "coverage_95" in k:   # best = closest to the nominal 95 %
                vals = {n: -abs(v - 0.95) for n, v in vals.items()}
            if vals:
                best.setdefault(size, {})[k] = (min if k in lower else max)(vals, key=vals.get)
    return {"mean_over_seeds": table, "best": best}


# ----------------------------------------------------------------------------------------------- figures

def _figures(config, curves, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = config.data
    x, y, _, ood = test_grid(config)
    x = x[:, 0]
    files = []
    sizes = list(config.data.sizes)

    # Figure 4.4: the training sets (seed 0)
    fig, axes = plt.subplots(1, len(sizes), figsize=(4 * len(sizes), 3.6), squeeze=False)
    for ax, size in zip(axes[0], sizes):
        ds = make_dataset(config, size, 0)
        xx = np.linspace(d.x_low, d.x_high, 200)
        ax.plot(xx, xx ** 3, "k", lw=1, label="f(x) = x^3")
        ax.plot(ds.x[:, 0], ds.y[:, 0], "og", ms=3, alpha=0.6, label=f"{size} samples")
        ax.set_xlabel("x"), ax.set_ylabel("y"), ax.set_title(f"N = {size}"), ax.legend(loc="upper left")
    fig.tight_layout()
    files.append(_save(fig, out / "fig4_4_data.png", plt))

    def draw(ax_p, ax_e, name, size):
        mean, std = curves[(name, size)]
        ds = make_dataset(config, size, 0)
        ax_p.axvspan(d.x_low, d.x_high, color="r", alpha=0.08, label="training region")
        ax_p.plot(x, y, "k", lw=1, label="f(x)")
        ax_p.plot(x, mean, "--C0", lw=1, label="prediction")
        ax_p.fill_between(x, mean - 2 * std, mean + 2 * std, color="C0", alpha=0.4, label="+/- 2 std")
        ax_p.plot(ds.x[:, 0], ds.y[:, 0], "og", ms=2, alpha=0.5, label="data")
        ax_p.set_ylim(-225, 225), ax_p.set_xlim(d.test_low + 1, d.test_high - 1)
        ax_p.set_title(f"{LABELS[name]}, N = {size}"), ax_p.set_xlabel("x"), ax_p.set_ylabel("prediction")
        ax_p.legend(loc="upper left", fontsize=7)
        err = np.abs(y - mean)
        for sel, col, lab in ((~ood, "k", "id"), (ood, "C3", "ood")):
            ax_e.plot(std[sel], err[sel], "o", color=col, ms=3, label=f"{lab} points")
            fit = uq.metrics.error_std_fit(np.maximum(std[sel], 1e-12), err[sel])
            if math.isfinite(fit["slope"]):
                ss = np.linspace(std[sel].min(), std[sel].max(), 10)
                ax_e.plot(ss, fit["slope"] * ss + fit["intercept"], "--", color=col,
                          label=f"{lab} fit R^2 = {fit['r2']:.3f}")
        ax_e.set_xlabel("prediction std"), ax_e.set_ylabel("|prediction error|"), ax_e.legend(loc="upper left", fontsize=7)

    methods = list(config.methods)
    for size in sizes:   # Figure 4.5 (and one per size)
        fig, axes = plt.subplots(2, len(methods), figsize=(4 * len(methods), 7.6), squeeze=False)
        for j, name in enumerate(methods):
            draw(axes[0, j], axes[1, j], name, size)
        fig.tight_layout()
        files.append(_save(fig, out / f"fig4_5_n{size}.png", plt))
    if len(sizes) > 1:   # Figure 4.6: the larger sizes stacked
        rest = sizes[1:]
        fig, axes = plt.subplots(2 * len(rest), len(methods), figsize=(4 * len(methods), 3.8 * 2 * len(rest)),
                                 squeeze=False)
        for i, size in enumerate(rest):
            for j, name in enumerate(methods):
                draw(axes[2 * i, j], axes[2 * i + 1, j], name, size)
        fig.tight_layout()
        files.append(_save(fig, out / "fig4_6.png", plt))
    return files


def _save(fig, path: Path, plt) -> str:
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path.name


# ----------------------------------------------------------------------------------------------- sweeps

# dotted config key -> Hyper field; these can vary inside ONE jitted, vmapped group
TRACED_KEYS = {"train.lr": "lr", "train.weight_decay": "weight_decay", "train.beta": "beta",
               "train.clip_norm": "clip_norm", "mc_dropout.rate": "dropout_rate",
               "mimo.input_repetition": "input_repetition"}


def _group_hypers(config: Uq1dConfig, name: str, traced: dict, r: int) -> uq.Hyper:
    """``Hyper`` with leading axis [R]: the config's values, replaced by ``traced[key]`` (float [R]) where the
    key is given (dropout rate only for MC-dropout, input repetition only for MIMO)."""
    hyper = hyper_for(config, name)
    fields = {f: jnp.broadcast_to(getattr(hyper, f), (r,)) for f in hyper._fields}
    for key, f in TRACED_KEYS.items():
        if key in traced and not (f == "dropout_rate" and name != "mc_dropout") \
                and not (f == "input_repetition" and name != "mimo"):
            vals = np.asarray(traced[key], np.float32).reshape(-1)
            if vals.shape[0] != r:
                raise ValueError(f"traced[{key!r}]: expected {r} values, got {vals.shape[0]}")
            fields[f] = jnp.asarray(vals)
    return uq.Hyper(**fields)


def make_group_trainer(config: Uq1dConfig):
    """``train_group(seeds, traced=None, put=None) -> list[dict]`` for runs sharing ``config``'s shapes (see
    ``train_group``), with its jitted train / predict functions built once: calling it again (other seeds,
    other traced values, another run count R) reuses them (one compilation per R)."""
    jobs = [(size, name) for size in config.data.sizes for name in config.methods]
    fns = {(size, name): (jax.jit(jax.vmap(build_train(config, name)[0])), predictor(config, name))
           for size, name in jobs}

    def trainer(seeds, traced: dict | None = None, put=None) -> list[dict]:
        seeds = [int(s) for s in np.asarray(seeds).reshape(-1)]
        traced = dict(traced or {})
        unknown = sorted(set(traced) - set(TRACED_KEYS))
        if unknown:
            raise ValueError(f"traced: keys {unknown} cannot be traced; expected some of {sorted(TRACED_KEYS)}")
        if not seeds:
            raise ValueError("seeds: expected at least one seed, got none")
        r = len(seeds)
        put = put if put is not None else (lambda t: t)
        out = [dict() for _ in range(r)]
        for size in config.data.sizes:
            data = make_datasets(config, size, seeds)
            keys = train_keys(config, size, seeds)
            for name in config.methods:
                train_fn, predict_fn = fns[(size, name)]
                hypers = _group_hypers(config, name, traced, r)
                k, d, h = put((keys, data, hypers))
                params, met = train_fn(k, d, h)
                scores = evaluate(config, name, params, h, k, predict_fn)
                losses = _to_host(met["loss"])
                for i, sc in enumerate(scores):
                    sc["final_train_loss"] = float(np.mean(losses[i, ..., -1]))
                    out[i].setdefault(name, {})[str(size)] = sc
        return out

    return trainer


def train_group(config: Uq1dConfig, seeds, traced: dict | None = None, put=None) -> list[dict]:
    """Train and score R runs that share ``config`` except for the seed and the traced keys.

    ``seeds``: int array [R]; ``traced``: {dotted key of ``TRACED_KEYS``: float array [R]} (missing keys take
    the config's value); ``put``: optional ``tree -> tree`` placing arrays with a leading run axis (e.g.
    sharded over devices). For every size and method of ``config``: one ``jax.jit(jax.vmap(train))`` call over
    the R runs. Returns R dicts ``{method: {str(size): metrics summary (see evaluate) + "final_train_loss"}}``."""
    return make_group_trainer(config)(seeds, traced, put)


class _SweepAdapter:
    """What ``arj.sweep`` needs from a study: ``traced_keys`` (dotted config keys that may differ inside one
    group) and ``make_group_trainer(config) -> trainer(seeds [R], traced {key: float [R]}, put) -> R dicts``."""
    traced_keys = tuple(TRACED_KEYS)

    @staticmethod
    def make_group_trainer(config):
        return make_group_trainer(config)

    @staticmethod
    def train_group(config, seeds, traced, put=None):
        return train_group(config, seeds, traced, put)


SWEEP_ADAPTER = _SweepAdapter()   # found by arj.sweep as ``arj.experiments.uq1d.SWEEP_ADAPTER``


# ----------------------------------------------------------------------------------------------- CLI

def summary_lines(res: dict) -> list[str]:
    """The headline of a results dict, one line per row (``arj run`` prints them)."""
    lines = []
    for size, row in res["summary"]["mean_over_seeds"].items():
        for name, v in row.items():
            lines.append(f"N={size:>5} {LABELS[name]:>10}: R2 id {v['fit_id.r2']:.3f} ood {v['fit_ood.r2']:.3f}  "
                         f"OOD AUROC {v['ood_auroc']:.3f}  NLL {v['all.nll']:.2f}  miscal {v['all.miscal_area']:.3f}")
    return lines


def main(argv=None) -> int:
    """``python -m arj.experiments.uq1d [--config FILE] [--out DIR] [key=value ...]``: the same as ``arj run
    uq1d ...`` (one entry point; results in ``runs/uq1d-TIMESTAMP`` unless ``--out``)."""
    from arj.cli import main as cli_main

    return cli_main(["run", "uq1d", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
