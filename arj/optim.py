"""Layer 0: hand-written, pytree-aware optimizers and learning-rate schedules (no optax).

An optimizer is an ``Optimizer(init, update)`` pair of pure functions:

* ``init(params) -> state`` (a NamedTuple of pytrees shaped like ``params`` plus an int32 step count),
* ``update(grads, state, params, lr, weight_decay=0.0) -> (new_params, new_state)``.

``lr`` and ``weight_decay`` (and the constructor's momentum / betas / eps) may be TRACED scalars, so one
jitted training function can be vmapped over learning rates. All updates are elementwise on float32 leaves.

Update rules (PyTorch semantics, g = gradient, t = step count after increment):
* ``sgd(momentum, nesterov)``: g += wd * p; v = momentum * v + g; p -= lr * (g + momentum * v if nesterov
  else v) (momentum = 0 is plain SGD).
* ``adam(b1, b2, eps)``: g += wd * p (L2); m = b1 m + (1-b1) g; v = b2 v + (1-b2) g^2;
  p -= lr * (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps).
* ``adamw(b1, b2, eps)``: decoupled weight decay p -= lr * wd * p, then the Adam step on the raw g.

Plus ``clip_by_global_norm`` and schedules ``constant``, ``cosine_decay``, ``linear_warmup``,
``warmup_cosine`` (each ``step -> lr``; ``step`` an int or traced int; ``lr`` may be traced) and
``make_schedule(name, ...)`` to pick one by name.
"""
from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Optimizer", "SgdState", "AdamState", "sgd", "adam", "adamw", "get_optimizer", "global_norm",
           "clip_by_global_norm", "constant", "cosine_decay", "linear_warmup", "warmup_cosine", "make_schedule"]

_tm = jax.tree_util.tree_map


class Optimizer(NamedTuple):
    """``init(params) -> state``; ``update(grads, state, params, lr, weight_decay=0.0) -> (params, state)``."""
    init: Callable
    update: Callable


class SgdState(NamedTuple):
    count: Any
    velocity: Any


class AdamState(NamedTuple):
    count: Any
    mu: Any
    nu: Any


def _zeros_like(tree):
    return _tm(lambda p: jnp.zeros_like(p), tree)


def sgd(momentum: float = 0.9, nesterov: bool = False) -> Optimizer:
    """SGD with (optionally Nesterov) momentum and L2 weight decay, PyTorch's update rule."""
    def init(params):
        return SgdState(jnp.zeros((), jnp.int32), _zeros_like(params))

    def update(grads, state, params, lr, weight_decay=0.0):
        g = _tm(lambda gi, p: gi + weight_decay * p, grads, params)
        v = _tm(lambda vi, gi: momentum * vi + gi, state.velocity, g)
        d = _tm(lambda gi, vi: gi + momentum * vi, g, v) if nesterov else v
        new = _tm(lambda p, di: p - lr * di, params, d)
        return new, SgdState(state.count + 1, v)

    return Optimizer(init, update)


def _adam(b1, b2, eps, decoupled):
    def init(params):
        return AdamState(jnp.zeros((), jnp.int32), _zeros_like(params), _zeros_like(params))

    def update(grads, state, params, lr, weight_decay=0.0):
        t = state.count + 1
        tf = t.astype(jnp.float32)
        if not decoupled:
            grads = _tm(lambda g, p: g + weight_decay * p, grads, params)
        mu = _tm(lambda m, g: b1 * m + (1.0 - b1) * g, state.mu, grads)
        nu = _tm(lambda v, g: b2 * v + (1.0 - b2) * g * g, state.nu, grads)
        c1 = 1.0 - jnp.power(b1, tf)
        c2 = 1.0 - jnp.power(b2, tf)

        def step(p, m, v):
            if decoupled:
                p = p - lr * weight_decay * p
            return p - lr * (m / c1) / (jnp.sqrt(v / c2) + eps)

        new = _tm(step, params, mu, nu)
        return new, AdamState(t, mu, nu)

    return Optimizer(init, update)


def adam(b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8) -> Optimizer:
    """Adam (Kingma & Ba) with bias correction and optional L2 weight decay (added to the gradient)."""
    return _adam(b1, b2, eps, decoupled=False)


def adamw(b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8) -> Optimizer:
    """AdamW (Loshchilov & Hutter): Adam with decoupled weight decay ``p -= lr * weight_decay * p``."""
    return _adam(b1, b2, eps, decoupled=True)


def get_optimizer(name: str, **kwargs) -> Optimizer:
    """``"sgd"``, ``"adam"`` or ``"adamw"`` with constructor ``kwargs``."""
    table = {"sgd": sgd, "adam": adam, "adamw": adamw}
    if name not in table:
        raise ValueError(f"optimizer: unknown {name!r}; expected one of {sorted(table)}")
    return table[name](**kwargs)


def global_norm(tree) -> jax.Array:
    """sqrt of the sum of squares of every leaf (float32 scalar)."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in leaves))


def clip_by_global_norm(tree, max_norm):
    """Scale ``tree`` by ``min(1, max_norm / global_norm(tree))``; ``max_norm`` may be traced; ``inf``
    (or any value >= the norm) leaves it unchanged. Returns ``(clipped_tree, norm_before)``."""
    n = global_norm(tree)
    scale = jnp.where(n > max_norm, max_norm / jnp.maximum(n, 1e-30), 1.0)
    return _tm(lambda x: x * scale, tree), n


# ----------------------------------------------------------------------------------------------- schedules

def constant(lr) -> Callable:
    """``step -> lr``."""
    return lambda step: jnp.asarray(lr, jnp.float32) * jnp.ones((), jnp.float32)


def cosine_decay(lr, total_steps: int, final_fraction: float = 0.0) -> Callable:
    """Cosine from ``lr`` at step 0 to ``lr * final_fraction`` at ``total_steps`` (held after)."""
    if int(total_steps) < 1:
        raise ValueError(f"total_steps: expected a positive int, got {total_steps}")

    def f(step):
        frac = jnp.clip(jnp.asarray(step, jnp.float32) / total_steps, 0.0, 1.0)
        cos = 0.5 * (1.0 + jnp.cos(math.pi * frac))
        return lr * (final_fraction + (1.0 - final_fraction) * cos)

    return f


def linear_warmup(lr, warmup_steps: int) -> Callable:
    """Linear ramp ``lr * (step + 1) / warmup_steps`` for the first ``warmup_steps`` steps, then ``lr``."""
    w = int(warmup_steps)
    if w < 0:
        raise ValueError(f"warmup_steps: expected >= 0, got {warmup_steps}")
    return lambda step: lr * jnp.minimum(1.0, (jnp.asarray(step, jnp.float32) + 1.0) / max(w, 1))


def warmup_cosine(lr, warmup_steps: int, total_steps: int, final_fraction: float = 0.0) -> Callable:
    """Linear warmup over ``warmup_steps``, then cosine decay to ``lr * final_fraction`` at ``total_steps``."""
    w = int(warmup_steps)
    if not 0 <= w < int(total_steps):
        raise ValueError(f"warmup_steps: expected 0 <= warmup_steps < total_steps={total_steps}, got {w}")
    cos = cosine_decay(lr, int(total_steps) - w, final_fraction)
    warm = linear_warmup(lr, w)

    def f(step):
        s = jnp.asarray(step, jnp.float32)
        return jnp.where(s < w, warm(s), cos(s - w))

    return f


def make_schedule(name: str, lr, total_steps: int, warmup_steps: int = 0, final_fraction: float = 0.0):
    """Schedule by name: ``"constant"``, ``"cosine"``, ``"warmup"`` (linear warmup then constant) or
    ``"warmup_cosine"``."""
    if name == "constant":
        return constant(lr)
    if name == "cosine":
        return cosine_decay(lr, total_steps, final_fraction)
    if name == "warmup":
        return linear_warmup(lr, warmup_steps)
    if name == "warmup_cosine":
        return warmup_cosine(lr, warmup_steps, total_steps, final_fraction)
    raise ValueError(f"schedule: unknown {name!r}; expected constant, cosine, warmup or warmup_cosine")
