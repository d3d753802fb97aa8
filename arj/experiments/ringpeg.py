"""Layer 4: the visual uncertainty study of thesis Section 4.2.2, ring-on-peg (Figures 4.7-4.11).

A wrist camera looks down past the ring held by the floating gripper at a square peg; CNN regressors map
one flat-shaded colour image to the correction ``[x, y, yaw]`` that aligns ring and peg (the label
convention, the camera and the shading are in ``arj.experiments._ringpeg_data``). Three uncertainty methods
(``arj.uq``): a deep ensemble (DE, Gaussian NLL, log-variance heads, members vmapped), MC-dropout (dropout
after every hidden layer, squared error, ``passes`` test passes) and MIMO (M heads, squared error), are
trained on images at the training height and tested on an in-distribution set and three
out-of-distribution sets: hr (top-down trajectories through other heights), sor (an unseen sphere rolling
past the peg) and smor (several unseen objects around the peg).

Labels are standardised for training (divided by their half range: ``train_half_range`` m for x, y and
``yaw_range_deg`` for yaw); predictions and stds are mapped back and reported in cm / cm / deg.

Outputs (``run``): ``results.json`` (config, data summary, parameters, timing, ``metrics[method][set]
[output]`` = ``arj.uq.metrics.summary`` on ID test + that set (``id`` = the ID test set alone), Pearson R of
|error| vs std, percent change of the mean std on each OOD set vs ID, headline), ``config.toml`` and the
figures ``fig4_7_9_examples.png`` (example inputs), ``fig4_8_error_std.png``, ``fig4_10_std_change.png``,
``fig4_11_x_profiles.png``; ``recalibration[method][output]`` (``recalibrate``): every calibration metric before
and after std scaling and isotonic recalibration fitted on half the ID test set, on the other half and on each
OOD set.

Seeds (``seeds``, default 1): the data sets are rendered once (``seed``) and every method is trained
``seeds`` times through one compiled program with keys ``train_key(config, name, k)``. ``metrics``,
``predictions`` and the figures are seed 0's (the single-seed study's), the figures with the spread over the
seeds drawn on them (``seed_values``: R's range, std-change min-max bars, min-max bands); ``summary_over_seeds`` holds every
headline number per seed with its mean and 95 % t interval, and ``claims`` / ``claims_table`` the verdict on
each claim of Chapter 4 (``arj.experiments._ringpeg_claims``: reproduced / not reproduced / inconclusive).

Resuming: with an output folder, each finished training seed (every method) is saved at once as
``seeds/seed_K.json`` (config, device, label digest, train / predict seconds, loss curves) and
``seeds/seed_K.npz`` (its predictions, float64). ``arj run ringpeg --out DIR --resume`` (``run(...,
resume=True)``) continues an interrupted run in DIR: same config except ``seeds`` / ``figures``
(``check_resume``), same device kind; the seeds found are loaded, the rest trained, and the results equal an
uninterrupted run's.

``python -m arj.experiments.ringpeg [--config FILE] [--out DIR] [key=value ...]`` or ``arj run ringpeg``.
The default config is small (CPU, minutes); ``configs/ringpeg_thesis.toml`` is the thesis' size (GPU).
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from arj import config as cfglib
from arj import nn, uq
from arj.progress import status
from arj.experiments._main import prepare_out_dir
from arj.config import field
from arj.experiments import _ringpeg_data as D
from arj.experiments._ringpeg_claims import claim_rows, format_claims
from arj.io import atomic_write_json
from arj.nn import hashrng
from arj.uq.verdict import seed_ci

__all__ = ["DataConfig", "NetConfig", "TrainConfig", "DeepEnsembleConfig", "McDropoutConfig", "MimoConfig",
           "RingpegConfig", "METHODS", "SETS", "OOD_SETS", "OUTPUTS", "Datasets", "make_datasets", "label_scale",
           "method_for", "net_for", "hyper_for", "settings_for", "train_key", "predict_key", "compile_train",
           "train_method", "predict_images", "evaluate", "seed_values",
           "check_resume", "run", "main"]

METHODS = ("deep_ensemble", "mc_dropout", "mimo")
LABELS = {"deep_ensemble": "DE", "mc_dropout": "MC-dropout", "mimo": "MIMO"}
OOD_SETS = ("hr", "sor", "smor")
SETS = ("id",) + OOD_SETS
OUTPUTS = ("x", "y", "yaw")
UNITS = ("cm", "cm", "deg")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Images and data sets. Heights are TCP heights above the table (m); offsets are the gripper's from the
    aligned pose (x, y uniform in +/- ``train_half_range`` m, yaw uniform in +/- ``yaw_range_deg``)."""
    image_size: int = field(32, ge=8, help="square image side (pixels)")
    supersample: int = field(2, ge=1, help="render s*size and block-average (anti-aliasing)")
    cam_offset: tuple[float, float, float] = field((0.0, 0.0, -0.12), help="wrist camera in the EE frame (m)")
    n_train: int = field(1000, ge=2)
    n_test: int = field(300, ge=2, help="in-distribution test images")
    train_z: float = field(0.15, gt=0.1)
    train_half_range: float = field(0.08, gt=0.0, le=0.1)
    yaw_range_deg: float = field(8.0, gt=0.0, le=40.0)
    hr_traj: int = field(10, ge=1)
    hr_steps: int = field(50, ge=2)
    hr_z_start: float = field(0.20, gt=0.1)
    hr_z_end: float = field(0.11, gt=0.1)
    sor_passes: int = field(6, ge=1)
    sor_steps: int = field(50, ge=2)
    sor_path_half_length: float = field(0.4, gt=0.0, help="sphere path from -L to +L along its line (m)")
    sor_pass_distance: tuple[float, float] = field((0.08, 0.12), gt=0.0, help="closest approach to the peg (m)")
    smor_n: int = field(300, ge=1)
    smor_objects: int = field(4, ge=1)
    smor_ring: tuple[float, float] = field((0.08, 0.16), gt=0.0, help="distance of smor objects from the peg (m)")
    distractor_seed: int = field(0, ge=0, help="first seed tried for the distractor shapes / colours")
    render_chunk: int = field(8192, ge=256, help="rays per render tile")
    render_batch: int = field(256, ge=1, help="scenes per render batch")

    def __post_init__(self):
        if self.sor_pass_distance[0] > self.sor_pass_distance[1] or self.smor_ring[0] > self.smor_ring[1]:
            raise ValueError(f"sor_pass_distance / smor_ring: expected (low, high) with low <= high, got "
                             f"{self.sor_pass_distance}, {self.smor_ring}")


@dataclasses.dataclass(frozen=True)
class NetConfig:
    """One CNN regressor (``arj.nn.cnn_regressor``): strided 3x3 convs, then dense layers."""
    channels: tuple[int, ...] = field((8, 16, 32, 32), ge=1)
    fc: tuple[int, ...] = field((64,), ge=1)
    norm: str = field("none", choices=("none", "layer", "group"))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    optimizer: str = field("adam", choices=("adam", "adamw", "sgd"))
    lr: float = field(2e-3, gt=0.0)
    batch_size: int = field(32, ge=1)
    epochs: int = field(20, ge=1)
    weight_decay: float = field(0.0, ge=0.0)
    clip_norm: float = field(0.0, ge=0.0)
    schedule: str = field("cosine", choices=("constant", "cosine", "warmup", "warmup_cosine"))
    warmup_steps: int = field(0, ge=0)
    members: str = field("map", choices=("map", "vmap"),
                         help="deep-ensemble members one after the other (map) or batched (vmap); see uq.TrainSettings")
    unroll: int = field(1, ge=1, help="lax.scan unroll factor of the training loop (uq.TrainSettings.unroll)")


@dataclasses.dataclass(frozen=True)
class DeepEnsembleConfig:
    members: int = field(5, ge=1)
    head: str = field("logvar", choices=("logvar", "softplus"))
    loss: str = field("nll", choices=("nll", "beta_nll"))
    beta: float = field(0.5, ge=0.0, le=1.0)
    net: NetConfig = field(default_factory=NetConfig)


@dataclasses.dataclass(frozen=True)
class McDropoutConfig:
    rate: float = field(0.1, ge=0.0, lt=1.0)
    passes: int = field(20, ge=1)
    net: NetConfig = field(default_factory=lambda: NetConfig(channels=(16, 32, 64, 64), fc=(128,)))


@dataclasses.dataclass(frozen=True)
class MimoConfig:
    heads: int = field(3, ge=1)
    input_repetition: float = field(0.0, ge=0.0, le=1.0)
    batch_repetitions: int = field(1, ge=1)
    net: NetConfig = field(default_factory=lambda: NetConfig(channels=(16, 32, 64, 64), fc=(128,)))


@dataclasses.dataclass(frozen=True)
class RingpegConfig:
    """The ring-on-peg study (default: small, for a CPU in minutes)."""
    methods: tuple[str, ...] = field(METHODS, choices=METHODS)
    seed: int = field(0, ge=0, help="seed of the rendered data sets and of the first training seed")
    seeds: int = field(1, ge=1, le=100, help="training seeds per method (the data sets are rendered once and "
                                             "shared); >= 2 gives confidence intervals and claim verdicts")
    figures: bool = field(True)
    predict_batch: int = field(256, ge=1, help="images per prediction batch")
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    deep_ensemble: DeepEnsembleConfig = field(default_factory=DeepEnsembleConfig)
    mc_dropout: McDropoutConfig = field(default_factory=McDropoutConfig)
    mimo: MimoConfig = field(default_factory=MimoConfig)

    def __post_init__(self):
        if len(self.methods) < 1 or len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods: expected distinct names from {METHODS}, got {self.methods}")
        if self.data.n_train < self.train.batch_size:
            raise ValueError(f"data.n_train={self.data.n_train}: expected >= train.batch_size={self.train.batch_size}")


# ----------------------------------------------------------------------------------------------- data

@dataclasses.dataclass(frozen=True, eq=False)
class Datasets:
    """Rendered images and labels of every set (NumPy): ``images[name]`` float32[N, H, W, 3] in [0, 1],
    ``labels[name]`` float32[N, 3] (m, m, rad; see ``_ringpeg_data``), ``offsets[name]`` (= -labels),
    ``z[name]`` float32[N] TCP heights (m), ``traj[name]`` int32[N] trajectory / pass index (-1 = none),
    ``distractor_poses[name]`` float32[N, n_distractors, 3] or None, for the sets ``("train",) + SETS``;
    ``scenes`` the ``RingpegScenes``; ``render_s`` {set: seconds, its share of its render call}."""

    scenes: D.RingpegScenes
    images: dict
    labels: dict
    z: dict
    traj: dict
    render_s: dict
    distractor_poses: dict

    @property
    def offsets(self):
        return {k: -v for k, v in self.labels.items()}


def label_scale(config: RingpegConfig) -> np.ndarray:
    """float32[3] label half ranges (m, m, rad): standardised label = label / scale, in [-1, 1] for ID."""
    d = config.data
    return np.asarray([d.train_half_range, d.train_half_range, math.radians(d.yaw_range_deg)], np.float32)


def make_datasets(config: RingpegConfig, progress: bool = False) -> Datasets:
    """Render every set: the training, ID test and hr sets in ONE batched (chunked) render call of the clean
    scene, the sor and smor sets in one call of the distractor scene. Deterministic per ``config.seed``."""
    d = config.data
    scenes = D.build_scenes(d.image_size, d.supersample, d.smor_objects, d.distractor_seed, d.cam_offset)
    k_train, k_test, k_hr, k_sor, k_smor = jax.random.split(jax.random.key(int(config.seed)), 5)
    h, yr = d.train_half_range, d.yaw_range_deg
    kw = dict(supersample=d.supersample, chunk=d.render_chunk, batch=d.render_batch)
    images, labels, zs, trajs, times, dposes = {}, {}, {}, {}, {}, {}
    off_hr, z_hr, tr_hr = D.hr_set(k_hr, d.hr_traj, d.hr_steps, d.hr_z_start, d.hr_z_end, h, yr)
    off_sor, dp_sor, tr_sor = D.sor_set(k_sor, scenes, d.sor_passes, d.sor_steps, h, yr, d.sor_path_half_length,
                                        d.sor_pass_distance)
    off_smor, dp_smor = D.smor_set(k_smor, scenes, d.smor_n, h, yr, d.smor_ring)
    none = lambda n: np.full(n, -1, np.int32)  # noqa: E731
    # name: (offsets, z, traj, distractor poses); the clean-scene sets (train, id, hr) are rendered in ONE
    # batched call, the distractor-scene sets (sor, smor) in another
    groups = (
        (scenes.clean, {"train": (D.sample_offsets(k_train, d.n_train, h, yr), d.train_z, none(d.n_train), None),
                        "id": (D.sample_offsets(k_test, d.n_test, h, yr), d.train_z, none(d.n_test), None),
                        "hr": (off_hr, z_hr, tr_hr, None)}),
        (scenes.distract, {"sor": (off_sor, d.train_z, tr_sor, dp_sor),
                           "smor": (off_smor, d.train_z, none(d.smor_n), dp_smor)}),
    )
    for scene, sets in groups:
        names = list(sets)
        offs = [jnp.asarray(sets[n][0], jnp.float32) for n in names]
        z = jnp.concatenate([jnp.broadcast_to(jnp.asarray(sets[n][1], jnp.float32), o.shape[:1])
                             for n, o in zip(names, offs)])
        dps = [sets[n][3] for n in names]
        dp = None if dps[0] is None else jnp.concatenate(dps)
        off = jnp.concatenate(offs)
        _progress(f"rendering {' + '.join(names)} ({off.shape[0]} images)", progress)
        t0 = time.perf_counter()
        img = np.asarray(jax.block_until_ready(D.render_images(scene, D.gripper_poses(off, z), dp, **kw)))
        dt = time.perf_counter() - t0
        if not np.all(np.isfinite(img)):
            raise ValueError(f"render of sets {names}: non-finite pixels")
        start = 0
        for n, o in zip(names, offs):
            k = o.shape[0]
            sl = slice(start, start + k)
            images[n], labels[n] = img[sl], np.asarray(D.labels_from_offsets(o))
            zs[n], trajs[n] = np.asarray(z[sl]), np.asarray(sets[n][2], np.int32)
            dposes[n] = None if dp is None else np.asarray(dp[sl])
            times[n] = dt * k / off.shape[0]
            start += k
    return Datasets(scenes, images, labels, zs, trajs, times, dposes)


# ----------------------------------------------------------------------------------------------- models

def _check_method(name):
    if name not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {name!r}")


def method_for(config: RingpegConfig, name: str) -> uq.Method:
    """The static ``arj.uq.Method`` of ``name``."""
    _check_method(name)
    if name == "deep_ensemble":
        c = config.deep_ensemble
        return uq.deep_ensemble(c.members, head=c.head, loss=c.loss)
    if name == "mc_dropout":
        return uq.mc_dropout(config.mc_dropout.passes)
    c = config.mimo
    return uq.mimo(c.heads, batch_repetitions=c.batch_repetitions)


def net_for(config: RingpegConfig, name: str) -> nn.Layer:
    """The CNN of ``name``: ``[B, H, W, 3 * heads] -> [B, method.net_outputs(3)]``."""
    m = method_for(config, name)
    c = getattr(config, name).net
    return nn.cnn_regressor(m.net_outputs(3), c.channels, fc=c.fc, norm=None if c.norm == "none" else c.norm,
                            dropout=config.mc_dropout.rate if name == "mc_dropout" else None)


def settings_for(config: RingpegConfig) -> uq.TrainSettings:
    t = config.train
    return uq.TrainSettings(epochs=t.epochs, batch_size=t.batch_size, optimizer=t.optimizer, schedule=t.schedule,
                            warmup_steps=t.warmup_steps, members=t.members, unroll=t.unroll)


def hyper_for(config: RingpegConfig, name: str) -> uq.Hyper:
    _check_method(name)
    t = config.train
    return uq.make_hyper(lr=t.lr, weight_decay=t.weight_decay,
                         dropout_rate=config.mc_dropout.rate if name == "mc_dropout" else 0.0,
                         beta=config.deep_ensemble.beta,
                         input_repetition=config.mimo.input_repetition if name == "mimo" else 0.0,
                         clip_norm=t.clip_norm)


def params_per_network(config: RingpegConfig, name: str) -> int:
    """Parameters of ONE network of ``name`` (one DE member; the MC-dropout / MIMO net) at the image size."""
    m, net = method_for(config, name), net_for(config, name)
    s = config.data.image_size
    shapes = jax.eval_shape(lambda k: net.init(k, (1, s, s, 3 * m.heads))[1], hashrng.key(0))
    return int(sum(int(np.prod(a.shape)) for a in jax.tree_util.tree_leaves(shapes)))


def train_key(config: RingpegConfig, name: str, seed_index: int = 0):
    """The training key of method ``name`` for training seed ``seed_index`` (0 .. ``config.seeds`` - 1); seed 0
    is the single-seed study's key."""
    key = hashrng.fold_in(hashrng.key(int(config.seed)), METHODS.index(name) + 1)
    return key if seed_index == 0 else hashrng.fold_in(key, 1000 + int(seed_index))


def predict_key(config: RingpegConfig, seed_index: int = 0):
    """The key of the stochastic prediction passes (MC-dropout) for training seed ``seed_index``."""
    key = hashrng.fold_in(hashrng.key(int(config.seed)), 99)
    return key if seed_index == 0 else hashrng.fold_in(key, 1000 + int(seed_index))


def compile_train(config: RingpegConfig, name: str, images, labels_std):
    """``(train, data, hyper, compile_s)``: method ``name``'s training compiled ahead of time for ``images``
    float32[N, H, W, 3] and standardised labels float32[N, 3] (one jitted ``arj.uq.make_train`` call, DE
    members inside), to be called as ``train(key, data, hyper) -> (params, metrics)`` once per seed."""
    method, net = method_for(config, name), net_for(config, name)
    train = uq.make_train(method, net, settings_for(config))
    data = uq.Data(jnp.asarray(images, jnp.float32), jnp.asarray(labels_std, jnp.float32))
    hyper = hyper_for(config, name)
    t0 = time.perf_counter()
    fn = jax.jit(train).lower(train_key(config, name), data, hyper).compile()
    return fn, data, hyper, time.perf_counter() - t0


def train_method(config: RingpegConfig, name: str, images, labels_std, key=None):
    """Train ``name`` on ``images`` float32[N, H, W, 3] and standardised labels float32[N, 3]: one jitted
    ``arj.uq.make_train`` call (DE members vmapped inside), with ``key`` (default ``train_key(config, name)``).
    Returns ``(params, metrics, compile_s, train_s)``."""
    fn, data, hyper, compile_s = compile_train(config, name, images, labels_std)
    key = train_key(config, name) if key is None else key
    t1 = time.perf_counter()
    params, met = jax.block_until_ready(fn(key, data, hyper))
    return params, met, compile_s, time.perf_counter() - t1


def predict_images(config: RingpegConfig, name: str, params, images, key=None, predict_fn=None):
    """Predictive mean and std, float64[N, 3] each, in STANDARDISED label units, for ``images``
    float32[N, H, W, 3], ``config.predict_batch`` images per jitted call (MC-dropout's passes use keys
    derived from ``key`` and the batch index)."""
    method, net = method_for(config, name), net_for(config, name)
    fn = predict_fn or _predictor(method, net)
    key = predict_key(config) if key is None else key
    b = int(config.predict_batch)
    x = np.asarray(images, np.float32)
    means, stds = [], []
    for i in range(0, x.shape[0], b):
        xb = x[i:i + b]
        n = xb.shape[0]
        if n < b:   # pad the last batch: one compiled shape
            xb = np.concatenate([xb, np.broadcast_to(xb[:1], (b - n,) + xb.shape[1:])], 0)
        mean, var = fn(params, jnp.asarray(xb), hashrng.fold_in(key, i // b))
        means.append(np.asarray(mean, np.float64)[:n])
        stds.append(np.sqrt(np.maximum(np.asarray(var, np.float64)[:n], 0.0)))
    return np.concatenate(means), np.concatenate(stds)


def _predictor(method, net):
    @jax.jit
    def fn(params, x, key):
        p = uq.predict(method, net, params, x, key=key)
        return p.mean, p.var
    return fn


# ----------------------------------------------------------------------------------------------- metrics

def _pearson(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size < 2 or a.std() == 0 or b.std() == 0:
        return math.nan
    return float(np.corrcoef(a, b)[0, 1])


def evaluate(preds: dict, labels: dict) -> dict:
    """Metrics of one method. ``preds[set] = (mean, std)`` float[N, 3] and ``labels[set]`` float[N, 3] in
    REPORT units (cm, cm, deg) for every set of ``SETS``. Returns ``{set: {output: summary}}`` where the
    summary is ``arj.uq.metrics.summary`` of the ID test set alone (``id``) or of the ID test set + that OOD
    set with the OOD flags (``ood_auroc`` = detecting the OOD frames by their std) plus ``pearson_r`` (of
    |error| vs std on that set's own frames) and, for OOD sets, ``std_change_pct`` (100 * (mean OOD std /
    mean ID std - 1))."""
    out = {}
    m_id, s_id = preds["id"]
    y_id = labels["id"]
    for name in SETS:
        m, s = preds[name]
        y = labels[name]
        out[name] = {}
        for j, o in enumerate(OUTPUTS):
            sj = np.maximum(s[:, j], 1e-12)
            if name == "id":
                res = uq.metrics.summary(m[:, j], sj, y[:, j], np.zeros(m.shape[0], bool))
            else:
                res = uq.metrics.summary(np.concatenate([m_id[:, j], m[:, j]]),
                                         np.maximum(np.concatenate([s_id[:, j], s[:, j]]), 1e-12),
                                         np.concatenate([y_id[:, j], y[:, j]]),
                                         np.r_[np.zeros(len(y_id), bool), np.ones(len(y), bool)])
                res["std_change_pct"] = float(100.0 * (s[:, j].mean() / max(s_id[:, j].mean(), 1e-30) - 1.0))
            res["pearson_r"] = _pearson(np.abs(y[:, j] - m[:, j]), s[:, j])
            res["mae"] = float(np.mean(np.abs(y[:, j] - m[:, j])))
            out[name][o] = res
    return out


def recalibrate(preds: dict, labels: dict) -> dict:
    """Calibration before and after recalibration (``arj.uq.recalibration.recalibration_report``), per output:
    std scaling and the isotonic CDF map are fitted on the first half of the ID test set and reported on its
    second half (``id_rest``) and on each OOD set. ``preds`` / ``labels`` as ``evaluate``."""
    from arj.uq.recalibration import recalibration_report

    m_id, s_id = preds["id"]
    y_id = labels["id"]
    half = m_id.shape[0] // 2
    out = {}
    for j, o in enumerate(OUTPUTS):
        def trip(m, s, y, sel=slice(None)):
            return m[sel, j], np.maximum(s[sel, j], 1e-12), y[sel, j]

        sets = {"id_rest": trip(m_id, s_id, y_id, slice(half, None)),
                **{name: trip(*preds[name], labels[name]) for name in OOD_SETS}}
        out[o] = recalibration_report(trip(m_id, s_id, y_id, slice(0, half)), sets)
    return out


def _headline(metrics: dict) -> dict:
    """Per method: mean over outputs of the ID Pearson R (error ranking), of the OOD AUROC and of the std
    change over the three OOD sets (OOD separation); and which method is best on each."""
    table = {}
    for name, m in metrics.items():
        table[name] = {
            "id_pearson_r_mean": float(np.nanmean([m["id"][o]["pearson_r"] for o in OUTPUTS])),
            "ood_pearson_r_mean": float(np.nanmean([m[s][o]["pearson_r"] for s in OOD_SETS for o in OUTPUTS])),
            "ood_auroc_mean": float(np.nanmean([m[s][o]["ood_auroc"] for s in OOD_SETS for o in OUTPUTS])),
            "std_change_pct_mean": float(np.nanmean([m[s][o]["std_change_pct"] for s in OOD_SETS for o in OUTPUTS])),
            "id_mae": {o: m["id"][o]["mae"] for o in OUTPUTS},
            "id_nll_mean": float(np.nanmean([m["id"][o]["all"]["nll"] for o in OUTPUTS])),
            "ood_auroc": {s: float(np.nanmean([m[s][o]["ood_auroc"] for o in OUTPUTS])) for s in OOD_SETS},
        }
    best = {}
    for k in ("id_pearson_r_mean", "ood_pearson_r_mean", "ood_auroc_mean", "std_change_pct_mean"):
        vals = {n: v[k] for n, v in table.items() if math.isfinite(v[k])}
        if vals:
            best[k] = max(vals, key=vals.get)
    vals = {n: v["id_nll_mean"] for n, v in table.items() if math.isfinite(v["id_nll_mean"])}
    if vals:
        best["id_nll_mean"] = min(vals, key=vals.get)
    return {"per_method": table, "best": best}


def _over_seeds(seed_metrics: dict) -> dict:
    """Per method, each scalar of the headline (``_headline``) over the training seeds: ``per_seed`` values and
    their mean with a 95 % t interval (``arj.uq.verdict.seed_ci``; no interval for one seed)."""
    out = {}
    for name, runs in seed_metrics.items():
        heads = [_headline({name: m})["per_method"][name] for m in runs]
        flat = [{**{k: v for k, v in h.items() if not isinstance(v, dict)},
                 **{f"id_mae_{o}": h["id_mae"][o] for o in OUTPUTS},
                 **{f"ood_auroc_{st}": h["ood_auroc"][st] for st in OOD_SETS}} for h in heads]
        out[name] = {}
        for k in flat[0]:
            v = np.asarray([f[k] for f in flat], np.float64)
            ci = seed_ci(v) if np.all(np.isfinite(v)) else {"mean": float("nan"), "lo": float("nan"),
                                                             "hi": float("nan"), "n": int(v.size)}
            out[name][k] = {"per_seed": v.tolist(), **ci}
    return out


# ----------------------------------------------------------------------------------------------- run

def _progress(msg, progress):
    status("ringpeg", msg, progress)


def _report_units(a):
    """Labels / predictions (m, m, rad) -> (cm, cm, deg)."""
    return np.asarray(a, np.float64) * np.array([100.0, 100.0, 180.0 / math.pi])


SEED_FORMAT = 1                  # version of the seeds/seed_K.{json,npz} files
_NOT_PER_SEED = ("seeds", "figures")   # config keys a finished seed does not depend on


def _seed_config(config: RingpegConfig) -> dict:
    """The config a training seed's results depend on: all of it except ``seeds`` and ``figures``."""
    d = cfglib.to_dict(config)
    return {k: v for k, v in d.items() if k not in _NOT_PER_SEED}


def _device_name() -> str:
    dev = jax.devices()[0]
    return f"{jax.default_backend()}:{dev.device_kind}"


def _labels_digest(labels_rep: dict) -> str:
    import hashlib

    h = hashlib.sha256()
    for s in SETS:
        h.update(np.ascontiguousarray(labels_rep[s], np.float64).tobytes())
    return h.hexdigest()


def _diff_keys(a, b, prefix="") -> list[str]:
    """Dotted keys where the nested dicts ``a`` and ``b`` differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def _save_seed(out: Path, k: int, record: dict, preds: dict) -> None:
    """Seed ``k``'s predictions (``seeds/seed_K.npz``, float64, no pickles) and record (``seeds/seed_K.json``,
    written last: a seed counts as done once its JSON exists). Both atomic."""
    import io as _io

    from arj.io import atomic_write_bytes

    buf = _io.BytesIO()
    np.savez(buf, **{f"{name}__{s}__{w}": np.asarray(p[i], np.float64)
                     for name, ps in preds.items() for s, p in ps.items() for i, w in enumerate(("mean", "std"))})
    atomic_write_bytes(out / "seeds" / f"seed_{k}.npz", buf.getvalue())
    atomic_write_json(out / "seeds" / f"seed_{k}.json", record)


def _load_seeds(out: Path, config: RingpegConfig, labels_digest: str) -> dict:
    """``{k: (record, preds)}`` of the seeds already finished in ``out/seeds`` (k < ``config.seeds``); refuses
    (``arj.io.OutDirError``) a seed file of another config, device, data or format."""
    import json

    from arj.io import OutDirError

    done = {}
    want, dev = _seed_config(config), _device_name()
    for k in range(config.seeds):
        jpath, npath = out / "seeds" / f"seed_{k}.json", out / "seeds" / f"seed_{k}.npz"
        if not jpath.is_file():
            continue
        try:
            rec = json.loads(jpath.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as e:
            raise OutDirError(f"{jpath}: not valid JSON ({e})") from e
        if not isinstance(rec, dict) or rec.get("format") != SEED_FORMAT or rec.get("seed_index") != k:
            raise OutDirError(f"{jpath}: not a ring-on-peg seed file (format {SEED_FORMAT}, seed_index {k})")
        diff = _diff_keys(rec.get("config"), want)
        if diff:
            raise OutDirError(f"{jpath}: trained with another config ({', '.join(diff[:6])} differ); resume only "
                              "with the config it was trained with")
        if rec.get("device") != dev:
            raise OutDirError(f"{jpath}: trained on {rec.get('device')}, this run is on {dev}; resume on the same "
                              "device kind")
        if rec.get("labels_sha256") != labels_digest:
            raise OutDirError(f"{jpath}: its data sets' labels differ from the ones rendered now")
        try:
            with np.load(npath, allow_pickle=False) as z:
                arrays = {n: np.asarray(z[n], np.float64) for n in z.files}
        except (OSError, ValueError) as e:
            raise OutDirError(f"{npath}: unreadable ({e})") from e
        preds = {}
        for name in config.methods:
            preds[name] = {}
            for s in SETS:
                try:
                    preds[name][s] = (arrays[f"{name}__{s}__mean"], arrays[f"{name}__{s}__std"])
                except KeyError as e:
                    raise OutDirError(f"{npath}: missing {e.args[0]}") from e
        done[k] = (rec, preds)
    return done


def check_resume(config: RingpegConfig, out_dir) -> Path:
    """The folder ``out_dir`` of an interrupted run, checked for ``resume``: it exists, holds no
    ``results.json`` (a finished run is never overwritten) and its ``config.toml`` equals ``config`` except
    ``seeds`` and ``figures`` (so a run may be resumed with more seeds). ``arj.io.OutDirError`` otherwise."""
    from arj.io import OutDirError

    out = Path(out_dir)
    if not out.is_dir():
        raise OutDirError(f"--resume {out}: no such folder")
    if (out / "results.json").exists():
        raise OutDirError(f"--resume {out}: holds results.json, the run is finished (copy its config.toml and seeds/ "
                          "into a new folder to add seeds)")
    if not (out / "config.toml").is_file():
        raise OutDirError(f"--resume {out}: no config.toml, not a ring-on-peg run folder")
    try:
        old = cfglib.load_config(RingpegConfig, out / "config.toml")
    except (cfglib.ConfigError, ValueError) as e:
        raise OutDirError(f"--resume {out}: its config.toml does not load ({e})") from e
    diff = _diff_keys(_seed_config(old), _seed_config(config))
    if diff:
        raise OutDirError(f"--resume {out}: its config.toml differs from this run's in {', '.join(diff[:6])}; resume "
                          "with the same config (only seeds and figures may change)")
    return out


def run(config: RingpegConfig | None = None, out_dir=None, progress: bool = True, resume: bool = False) -> dict:
    """Run the study (see the module docstring); returns the results dict and, with ``out_dir``, writes
    ``results.json``, ``config.toml`` and the figures there, and each training seed's predictions and timing as
    soon as it is done (``seeds/seed_K.json`` + ``.npz``). ``resume``: continue the interrupted run in
    ``out_dir`` (``check_resume``): seeds found there are loaded, not trained again (their train / predict
    times are the earlier run's; ``timing.resumed_seeds`` lists them), and the results equal an uninterrupted
    run's."""
    config = config if config is not None else RingpegConfig()
    if not isinstance(config, RingpegConfig):
        raise ValueError(f"config: expected RingpegConfig, got {type(config).__name__}")
    from arj.io import OutDirError

    if resume and out_dir is None:
        raise ValueError("resume: needs out_dir, the folder of the interrupted run")
    if resume:
        check_resume(config, out_dir)
    elif out_dir is not None and any(Path(out_dir, "seeds").glob("seed_*.json")):
        raise OutDirError(f"{out_dir} holds seeds/ of an interrupted run: resume it (arj run ... --resume) or choose "
                          "a new folder")
    out = prepare_out_dir(config, out_dir)       # refuses a folder holding results.json before any work
    t_start = time.perf_counter()
    data = make_datasets(config, progress)
    scale = label_scale(config)
    y_std = data.labels["train"] / scale
    labels_rep = {s: _report_units(data.labels[s]) for s in SETS}
    digest = _labels_digest(labels_rep)
    results = {"study": "ringpeg", "config": cfglib.to_dict(config),
               "data": {"image_shape": list(data.images["train"].shape[1:]),
                        "sizes": {k: int(v.shape[0]) for k, v in data.images.items()},
                        "label_scale": scale.tolist(), "label_units_internal": ["m", "m", "rad"],
                        "report_units": list(UNITS), "sphere_radius_m": data.scenes.sphere_radius,
                        "smor_objects": [dataclasses.asdict(x) for x in data.scenes.distract.info.distractors[1:]],
                        "label_convention": "label = (x_peg - x_tcp, y_peg - y_tcp, yaw_peg - yaw_tcp), world frame"},
               "params_per_network": {name: params_per_network(config, name) for name in config.methods},
               "timing": {"render_s": data.render_s, "compile_s": {}, "train_s": {}, "predict_s": {}},
               "final_train_loss": {}, "metrics": {}, "predictions": {}}
    done = _load_seeds(out, config, digest) if resume else {}
    if done:
        _progress(f"resuming: seeds {sorted(done)} done", progress)
    x_train = jnp.asarray(data.images["train"], jnp.float32)    # one device copy shared by the methods
    compiled = {}                                                 # name: (train fn, data, hyper, predictor)
    per_seed = {}                                                 # k: (record, preds)
    for k in range(config.seeds):   # seed by seed (every method), each through its one compiled program
        if k in done:
            per_seed[k] = done[k]
            continue
        rec = {"format": SEED_FORMAT, "seed_index": k, "config": _seed_config(config), "device": _device_name(),
               "labels_sha256": digest, "train_s": {}, "predict_s": {}, "loss": {}}
        preds_k = {}
        for name in config.methods:
            if name not in compiled:
                _progress(f"compiling {LABELS[name]}", progress)
                fn_train, tdata, hyper, c_s = compile_train(config, name, x_train, y_std)
                results["timing"]["compile_s"][name] = c_s
                compiled[name] = (fn_train, tdata, hyper, _predictor(method_for(config, name), net_for(config, name)))
            fn_train, tdata, hyper, fn = compiled[name]
            _progress(f"training {LABELS[name]}" + (f", seed {k + 1} of {config.seeds}" if config.seeds > 1 else ""),
                      progress)
            t0 = time.perf_counter()
            params, met = jax.block_until_ready(fn_train(train_key(config, name, k), tdata, hyper))
            rec["train_s"][name] = time.perf_counter() - t0
            loss = np.asarray(met["loss"], np.float64)
            rec["loss"][name] = loss.tolist()            # per epoch ([members, epochs] for DE)
            t0 = time.perf_counter()
            preds = {}
            for s in SETS:
                mean, std = predict_images(config, name, params, data.images[s], key=predict_key(config, k),
                                           predict_fn=fn)
                preds[s] = (_report_units(mean * scale), _report_units(std * scale))
            rec["predict_s"][name] = time.perf_counter() - t0
            preds_k[name] = preds
            del params
        if out is not None:
            _save_seed(out, k, rec, preds_k)
        per_seed[k] = (rec, preds_k)
    seed_metrics = {name: [evaluate(per_seed[k][1][name], labels_rep) for k in range(config.seeds)]
                    for name in config.methods}
    preds_all = per_seed[0][1]    # seed 0: the single-seed study's metrics, predictions and figures
    rec0 = per_seed[0][0]
    t = results["timing"]
    t["train_s_per_seed"] = {n: [per_seed[k][0]["train_s"][n] for k in range(config.seeds)] for n in config.methods}
    t["train_s"] = {n: float(sum(v)) for n, v in t["train_s_per_seed"].items()}
    t["predict_s"] = {n: float(sum(per_seed[k][0]["predict_s"][n] for k in range(config.seeds)))
                      for n in config.methods}
    t["resumed_seeds"] = sorted(done)
    for name in config.methods:
        results["final_train_loss"][name] = float(np.mean(np.asarray(rec0["loss"][name])[..., -1]))
        results["metrics"][name] = seed_metrics[name][0]
        results.setdefault("recalibration", {})[name] = recalibrate(preds_all[name], labels_rep)
        results["predictions"][name] = {s: {"mean": p[0].round(5).tolist(), "std": p[1].round(5).tolist()}
                                        for s, p in preds_all[name].items()}
    results["labels"] = {s: labels_rep[s].round(5).tolist() for s in SETS}
    results["z"] = {s: data.z[s].round(5).tolist() for s in SETS}
    results["summary"] = _headline(results["metrics"])
    results["seeds"] = int(config.seeds)
    results["summary_over_seeds"] = _over_seeds(seed_metrics)
    results["claims"] = claim_rows(seed_metrics)
    results["claims_table"] = format_claims(results["claims"])
    if out is not None:
        results["figures"] = []
        if config.figures:
            from arj.experiments._alignrepeat import pyplot_or_none
            plt = pyplot_or_none()
            if plt is not None:
                _progress("drawing figures", progress)
                results["figures"] = _figures(plt, config, data, preds_all, labels_rep, results["metrics"], out,
                                              seed_metrics, [per_seed[k][1] for k in range(config.seeds)])
    results["timing"]["total_s"] = time.perf_counter() - t_start
    if out is not None:
        atomic_write_json(out / "results.json", results)
    _progress(f"done in {results['timing']['total_s']:.1f} s\n", progress)
    return results


# ----------------------------------------------------------------------------------------------- figures

def _save(plt, fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path.name


def seed_values(seed_metrics: dict, name: str, s: str, key: str) -> np.ndarray:
    """float64[n_seeds, 3]: metric ``key`` (e.g. ``"std_change_pct"``, ``"pearson_r"``) of method ``name`` on set
    ``s`` for each training seed (rows) and output x, y, yaw (columns); ``seed_metrics[name]`` is the list of
    per-seed ``evaluate`` dicts. The figures draw its spread over the seeds."""
    return np.asarray([[m[s][o][key] for o in OUTPUTS] for m in seed_metrics[name]], np.float64)


def _figures(plt, config, data, preds, labels, metrics, out: Path, seed_metrics=None, seed_preds=None) -> list[str]:
    """The study's figures from seed 0's predictions ``preds``; with several training seeds (``seed_metrics``,
    ``seed_preds``: one entry per seed) the spread over the seeds is drawn too: the range of R in Figure 4.8's
    titles, the mean with min-max bars and one dot per seed in Figure 4.10, a band of the seeds' min-max std
    along each OOD set in Figure 4.11."""
    files = []
    methods = list(config.methods)
    n_seeds = len(seed_preds) if seed_preds else 1

    # Figures 4.7 / 4.9: example inputs, one row per set
    cols = 6
    fig, axes = plt.subplots(len(SETS), cols, figsize=(1.9 * cols, 2.0 * len(SETS)), squeeze=False)
    for i, s in enumerate(SETS):
        n = data.images[s].shape[0]
        for j, k in enumerate(np.linspace(0, n - 1, cols).astype(int)):
            ax = axes[i, j]
            ax.imshow(data.images[s][k], interpolation="nearest")
            lab = labels[s][k]
            ax.set_title(f"{s} z={data.z[s][k]:.2f}\n[{lab[0]:.1f}cm {lab[1]:.1f}cm {lab[2]:.1f}deg]", fontsize=6)
            ax.set_xticks([]), ax.set_yticks([])
    files.append(_save(plt, fig, out / "fig4_7_9_examples.png"))

    # Figure 4.8: |error| vs std on the ID test set, per method (rows) and output (columns)
    fig, axes = plt.subplots(len(methods), 3, figsize=(11, 3.2 * len(methods)), squeeze=False)
    for i, name in enumerate(methods):
        mean, std = preds[name]["id"]
        for j, o in enumerate(OUTPUTS):
            ax = axes[i, j]
            err = np.abs(labels["id"][:, j] - mean[:, j])
            ax.plot(std[:, j], err, ".", ms=3, color="C0", alpha=0.6)
            fit = uq.metrics.error_std_fit(np.maximum(std[:, j], 1e-12), err)
            if math.isfinite(fit["slope"]):
                ss = np.linspace(std[:, j].min(), std[:, j].max(), 10)
                ax.plot(ss, fit["slope"] * ss + fit["intercept"], "--k", lw=1)
            r = metrics[name]["id"][o]["pearson_r"]
            spread = ""
            if n_seeds > 1:
                rs = seed_values(seed_metrics, name, "id", "pearson_r")[:, j]
                spread = f" ({n_seeds} seeds: {rs.min():.2f} to {rs.max():.2f})"
            ax.set_title(f"{LABELS[name]}: {o}  R = {r:.2f}{spread}", fontsize=9)
            ax.set_xlabel(f"predicted std ({UNITS[j]})"), ax.set_ylabel(f"|error| ({UNITS[j]})")
    files.append(_save(plt, fig, out / "fig4_8_error_std.png"))

    # Figure 4.10: percent change of the mean std on each OOD set vs ID
    fig, axes = plt.subplots(len(OOD_SETS), len(methods), figsize=(3.4 * len(methods), 2.6 * len(OOD_SETS)),
                             squeeze=False)
    for i, s in enumerate(OOD_SETS):
        for j, name in enumerate(methods):
            ax = axes[i, j]
            if n_seeds > 1:   # mean over the seeds, min-max bar, one dot per seed
                v = seed_values(seed_metrics, name, s, "std_change_pct")
                mid = v.mean(0)
                ax.bar(OUTPUTS, mid, color=["C0", "C1", "C2"],
                       yerr=np.stack([mid - v.min(0), v.max(0) - mid]), capsize=3)
                for j in range(len(OUTPUTS)):
                    ax.plot(np.full(n_seeds, j), v[:, j], "o", color="k", ms=2.5)
                title = f"{s}: {LABELS[name]} (mean of {n_seeds} seeds)"
            else:
                ax.bar(OUTPUTS, [metrics[name][s][o]["std_change_pct"] for o in OUTPUTS], color=["C0", "C1", "C2"])
                title = f"{s}: {LABELS[name]}"
            ax.axhline(0, color="k", lw=0.8)
            ax.set_title(title, fontsize=9), ax.set_ylabel("std change vs ID (%)")
    files.append(_save(plt, fig, out / "fig4_10_std_change.png"))

    # Figure 4.11: x-offset error / std profiles along each OOD set, ID mean +/- 2 std bands shaded
    fig, axes = plt.subplots(len(OOD_SETS), len(methods), figsize=(4.2 * len(methods), 2.8 * len(OOD_SETS)),
                             squeeze=False)
    for j, name in enumerate(methods):
        m_id, s_id = preds[name]["id"]
        e_id = np.abs(labels["id"][:, 0] - m_id[:, 0])
        for i, s in enumerate(OOD_SETS):
            ax = axes[i, j]
            mean, std = preds[name][s]
            err = np.abs(labels[s][:, 0] - mean[:, 0])
            t = np.arange(err.shape[0])
            for v, col in ((e_id, "0.6"), (s_id[:, 0], "0.8")):
                ax.axhspan(max(v.mean() - 2 * v.std(), 0.0), v.mean() + 2 * v.std(), color=col, alpha=0.5, lw=0)
            if n_seeds > 1:   # the seeds' min-max of std x and |error x| along the set
                for col, per in (("C3", [np.abs(labels[s][:, 0] - p[name][s][0][:, 0]) for p in seed_preds]),
                                 ("C0", [p[name][s][1][:, 0] for p in seed_preds])):
                    ax.fill_between(t, np.min(per, 0), np.max(per, 0), color=col, alpha=0.2, lw=0)
            ax.plot(t, err, "-", color="C3", lw=0.8, label="|error x|")
            ax.plot(t, std[:, 0], "-", color="C0", lw=0.8,
                    label="std x" + (f" (seed 0; band: {n_seeds} seeds)" if n_seeds > 1 else ""))
            ax.set_title(f"{s}: {LABELS[name]}", fontsize=9), ax.set_xlabel("frame"), ax.set_ylabel("cm")
            if i == 0 and j == 0:
                ax.legend(fontsize=7, loc="upper right")
    files.append(_save(plt, fig, out / "fig4_11_x_profiles.png"))
    return files


# ----------------------------------------------------------------------------------------------- CLI

def summary_lines(res: dict) -> list[str]:
    """The headline of a results dict, one line per row (``arj run`` prints them)."""
    lines = []
    for name, v in res["summary"]["per_method"].items():
        lines.append(f"{LABELS[name]:>10}: ID MAE x {v['id_mae']['x']:.2f} cm y {v['id_mae']['y']:.2f} cm yaw "
                     f"{v['id_mae']['yaw']:.2f} deg | ID R {v['id_pearson_r_mean']:.2f} | OOD AUROC "
                     f"{v['ood_auroc_mean']:.3f} | std change {v['std_change_pct_mean']:+.0f} %")
    if res.get("seeds", 1) > 1:
        lines += ["", f"claims of Chapter 4 over {res['seeds']} seeds (mean over x, y, yaw):",
                  *res["claims_table"].splitlines()]
    return lines


def main(argv=None) -> int:
    """``python -m arj.experiments.ringpeg [--config FILE] [--out DIR] [key=value ...]``: the same as ``arj run
    ringpeg ...`` (one entry point; results in ``runs/ringpeg-TIMESTAMP`` unless ``--out``)."""
    from arj.cli import main as cli_main

    return cli_main(["run", "ringpeg", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
