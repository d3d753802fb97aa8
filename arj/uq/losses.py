"""Layer 3: regression losses for uncertainty-aware training (elementwise; callers reduce).

* ``variance_from_raw(raw, head, floor)``: the heteroscedastic head's raw output -> variance:
  ``"logvar"``: exp(raw) + floor (the network predicts the log-variance), ``"softplus"``:
  softplus(raw) + floor.
* ``gaussian_nll(mean, var, y)``: 0.5 * (log(2 pi var) + (y - mean)^2 / var), in nats.
* ``beta_nll(mean, var, y, beta)``: ``gaussian_nll * stop_gradient(var) ** beta`` (Seitzer et al. 2022,
  "On the pitfalls of heteroscedastic uncertainty estimation"); beta = 0 is the NLL, beta = 1 gives the mean
  the MSE gradient. ``beta`` may be traced.
* ``mse(mean, y)``: (y - mean)^2.
All take float32 arrays of one shape (broadcastable) and return that shape.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

__all__ = ["variance_from_raw", "gaussian_nll", "beta_nll", "mse", "HEADS", "LOSSES"]

HEADS = ("none", "logvar", "softplus")
LOSSES = ("nll", "beta_nll", "mse")


def variance_from_raw(raw, head: str = "logvar", floor: float = 1e-6):
    """Variance (> 0) from the raw variance output of a heteroscedastic head (see module docstring)."""
    if head == "logvar":
        return jnp.exp(raw) + floor
    if head == "softplus":
        return jax.nn.softplus(raw) + floor
    raise ValueError(f"head: expected 'logvar' or 'softplus' for a variance output, got {head!r}")


def gaussian_nll(mean, var, y):
    """Elementwise Gaussian negative log-likelihood of ``y`` under N(mean, var), nats."""
    return 0.5 * (jnp.log(2.0 * math.pi * var) + jnp.square(y - mean) / var)


def beta_nll(mean, var, y, beta):
    """Elementwise beta-NLL: ``gaussian_nll(mean, var, y) * stop_gradient(var) ** beta``."""
    return gaussian_nll(mean, var, y) * jax.lax.stop_gradient(var) ** beta


def mse(mean, y):
    """Elementwise squared error."""
    return jnp.square(y - mean)
