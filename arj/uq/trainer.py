"""Layer 3: one sweep-friendly trainer for deep ensembles, MC-dropout and MIMO.

``make_train(method, net, settings) -> train`` with ``train(key, data, hyper) -> (params, metrics)``:

* ``method``: a static ``arj.uq.method.Method`` (``deep_ensemble(...)``, ``mc_dropout(...)``, ``mimo(...)``),
* ``net``: an ``arj.nn`` ``Layer`` whose final layer has ``method.net_outputs(D)`` units (D = ``y.shape[-1]``),
  e.g. ``arj.nn.mlp(method.net_outputs(1), (50, 50), dropout=0.2 if MC-dropout else None)``,
* ``settings``: static ``TrainSettings`` (epochs, batch size, optimizer, schedule),
* ``key``: a JAX key or ``uint32[2]`` (randomness inside is ``arj.nn.hashrng``: cheap to compile),
* ``data``: ``Data(x [N, *in_shape] float32, y [N, D] float32)``,
* ``hyper``: ``Hyper`` of float32 scalars, any of which may be traced: ``lr``, ``weight_decay``,
  ``dropout_rate`` (drop probability; used by nets with dropout layers), ``beta`` (beta-NLL),
  ``input_repetition`` (MIMO), ``clip_norm`` (global-norm clipping, 0 = off).

The whole loop (epochs x minibatches of ``N // batch_size`` steps per epoch, the last partial batch dropped) is ONE
``lax.scan`` (``arj.optim.fit``, called under the caller's trace), so ``jax.jit(jax.vmap(train))(keys, data,
hypers)`` trains many seeds / hyperparameters in one call. Returned ``params``: the net's pytree, with a leading
member axis ``[M, ...]`` for deep ensembles. ``metrics``: ``{"loss": float32[E] per-epoch mean training loss ([M, E]
for deep ensembles)}``.

Methods:
* Deep ensemble: M members trained as one vmapped pytree; each member has its own initialisation and its
  own data order (vmap of the single-network loop over member keys).
* MC-dropout: one net with dropout after every hidden layer, trained with dropout on at rate
  ``hyper.dropout_rate``.
* MIMO (Havasi et al. 2021): the M inputs are concatenated along the last axis and the net outputs M heads;
  head m sees its own independently shuffled examples. ``hyper.input_repetition`` = probability that head
  m > 0 is given head 0's example instead; ``method.batch_repetitions`` = r: each batch holds r copies of
  head 0's examples, each paired with independently shuffled examples for the other heads (effective batch
  ``r * batch_size``).
Loss per step: mean over the batch and outputs, summed over MIMO heads.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from arj import optim, parallel
from arj.nn import hashrng
from arj.uq import losses as L
from arj.uq.method import Method, split_output, stack_heads

__all__ = ["TrainSettings", "Hyper", "make_hyper", "Data", "make_train", "stack_hypers"]


@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """Static training settings. optimizer: "adam" | "adamw" | "sgd"; schedule: "constant" | "cosine" |
    "warmup" | "warmup_cosine" (over the total number of steps); unroll: ``lax.scan`` unroll factor;
    members: how a deep ensemble's members train inside the one program -- "vmap" (batched: best for the
    small MLPs of the 1D study) or "map" (``lax.map``, one member after the other: best for CNNs, whose
    vmapped convolutions XLA lowers to slow grouped convolutions -- on one H100 the 20-member 0.9 M-parameter
    ring-on-peg ensemble took 36.2 s vmapped against 5.9 s member by member)."""
    epochs: int = 40
    batch_size: int = 5
    optimizer: str = "adam"
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    momentum: float = 0.9
    schedule: str = "constant"
    warmup_steps: int = 0
    final_fraction: float = 0.0
    unroll: int = 1
    members: str = "vmap"

    def __post_init__(self):
        if int(self.epochs) < 1:
            raise ValueError(f"epochs: expected a positive int, got {self.epochs}")
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size: expected a positive int, got {self.batch_size}")
        if self.optimizer not in ("adam", "adamw", "sgd"):
            raise ValueError(f"optimizer: expected adam, adamw or sgd, got {self.optimizer!r}")
        if self.schedule not in ("constant", "cosine", "warmup", "warmup_cosine"):
            raise ValueError(f"schedule: expected constant, cosine, warmup or warmup_cosine, got {self.schedule!r}")
        if int(self.unroll) < 1:
            raise ValueError(f"unroll: expected a positive int, got {self.unroll}")
        if self.members not in ("vmap", "map"):
            raise ValueError(f"members: expected vmap or map, got {self.members!r}")


class Hyper(NamedTuple):
    """Numeric hyperparameters, float32 scalars (or batched arrays under vmap); all may be traced."""
    lr: jax.Array
    weight_decay: jax.Array
    dropout_rate: jax.Array
    beta: jax.Array
    input_repetition: jax.Array
    clip_norm: jax.Array


def make_hyper(lr=1e-2, weight_decay=0.0, dropout_rate=0.0, beta=0.5, input_repetition=0.0,
               clip_norm=0.0) -> Hyper:
    """A ``Hyper`` of float32 arrays (scalars, or equal-shape arrays for a batch to vmap over)."""
    vals = dict(lr=lr, weight_decay=weight_decay, dropout_rate=dropout_rate, beta=beta,
                input_repetition=input_repetition, clip_norm=clip_norm)
    return Hyper(**{k: jnp.asarray(v, jnp.float32) for k, v in vals.items()})


def stack_hypers(hypers) -> Hyper:
    """Stack a list of scalar ``Hyper`` into one with a leading batch axis (for ``vmap``; one compiled program,
    ``arj.parallel.stack_trees``)."""
    return parallel.stack_trees(hypers)


class Data(NamedTuple):
    """Training set: ``x`` float32 [N, *in_shape], ``y`` float32 [N, D]."""
    x: jax.Array
    y: jax.Array


def _batch_indices(key, n, epochs, steps, batch, heads, reps, rho):
    """int32 [epochs * steps, heads, reps * batch] example indices (see module docstring)."""
    k_perm, k_rep = hashrng.split(key, 2)
    rows = 1 + (heads - 1) * reps
    perm = jnp.argsort(hashrng.bits(k_perm, (epochs, rows, n)), axis=-1).astype(jnp.int32)
    perm = perm[..., : steps * batch].reshape(epochs, rows, steps, batch)
    first = jnp.broadcast_to(perm[:, :1, :, None, :], (epochs, 1, steps, reps, batch))
    if heads > 1:
        rest = perm[:, 1:].reshape(epochs, heads - 1, reps, steps, batch).transpose(0, 1, 3, 2, 4)
        idx = jnp.concatenate([first, rest], axis=1)  # [E, H, S, R, B]
    else:
        idx = first
    idx = idx.transpose(0, 2, 1, 3, 4).reshape(epochs * steps, heads, reps * batch)
    if heads > 1:
        rep = hashrng.uniform(k_rep, idx.shape) < rho
        rep = rep.at[:, 0].set(False)
        idx = jnp.where(rep, idx[:, :1], idx)
    return idx


def _make_optimizer(s: TrainSettings):
    if s.optimizer == "sgd":
        return optim.sgd(momentum=s.momentum)
    return optim.get_optimizer(s.optimizer, b1=s.b1, b2=s.b2, eps=s.eps)


def make_train(method: Method, net, settings: TrainSettings = TrainSettings()):
    """Build ``train(key, data, hyper) -> (params, metrics)`` (see the module docstring). Pure; jit / vmap
    it freely. Shapes (N, widths, members) are static: each distinct shape compiles once."""
    if not isinstance(method, Method):
        raise ValueError(f"method: expected an arj.uq Method, got {type(method).__name__}")
    if not isinstance(settings, TrainSettings):
        raise ValueError(f"settings: expected TrainSettings, got {type(settings).__name__}")
    opt = _make_optimizer(settings)
    heads, reps = method.heads, method.batch_repetitions

    def loss_of(mean, var, y, hyper):
        if method.loss == "mse":
            e = L.mse(mean, y)
        elif method.loss == "nll":
            e = L.gaussian_nll(mean, var, y)
        else:
            e = L.beta_nll(mean, var, y, hyper.beta)
        return e.mean(axis=(0, 2)).sum()  # mean over batch and outputs, sum over heads

    def train_single(key, data: Data, hyper: Hyper):
        n = data.x.shape[0]
        b = settings.batch_size
        if n < b:
            raise ValueError(f"data: {n} examples is fewer than batch_size={b}")
        if data.y.ndim != 2 or data.y.shape[0] != n:
            raise ValueError(f"data.y: expected shape [N={n}, D], got {data.y.shape}")
        steps = n // b
        total = settings.epochs * steps
        d = data.y.shape[-1]
        k_init, k_idx, k_drop = hashrng.split(key, 3)
        in_shape = (reps * b,) + data.x.shape[1:-1] + (data.x.shape[-1] * heads,)
        _, params = net.init(k_init, in_shape)
        idx = _batch_indices(k_idx, n, settings.epochs, steps, b, heads, reps, hyper.input_repetition)
        sched = optim.make_schedule(settings.schedule, hyper.lr, total, settings.warmup_steps,
                                    settings.final_fraction)
        clip = jnp.where(hyper.clip_norm > 0, hyper.clip_norm, jnp.inf)

        def step(carry, t, ix):
            p, s = carry
            xb = stack_heads(data.x[ix])          # [R*B, ..., H*C]
            yb = jnp.swapaxes(data.y[ix], 0, 1)   # [R*B, H, D]

            def f(pp):
                out = net.apply(pp, xb, key=hashrng.fold_in(k_drop, t), train=True,
                                dropout_rate=hyper.dropout_rate)
                mean, var = split_output(method, out, d)
                return loss_of(mean, var, yb, hyper)

            loss, g = jax.value_and_grad(f)(p)
            g, _ = optim.clip_by_global_norm(g, clip)
            p, s = opt.update(g, s, p, sched(t), hyper.weight_decay)
            return (p, s), loss

        # one lax.scan over all steps, inside the program the caller jits / vmaps
        fitted = optim.fit(step, (params, opt.init(params)), total, xs=idx, unroll=settings.unroll,
                           in_graph=True)
        params = fitted.state[0]
        return params, {"loss": fitted.losses.reshape(settings.epochs, steps).mean(-1)}

    def train(key, data: Data, hyper: Hyper):
        data = Data(jnp.asarray(data.x, jnp.float32), jnp.asarray(data.y, jnp.float32))
        k = hashrng.as_key(key)
        if method.kind == "deep_ensemble":
            keys = hashrng.split(k, method.members)
            if settings.members == "map":
                return lax.map(lambda kk: train_single(kk, data, hyper), keys)
            return jax.vmap(train_single, in_axes=(0, None, None))(keys, data, hyper)
        return train_single(k, data, hyper)

    return train
