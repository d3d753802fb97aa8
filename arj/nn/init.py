"""Layer 0: weight initialisers chosen by name.

An initialiser is ``init(key, shape, fan_in, fan_out) -> float32 array of shape``; keys are those of
``arj.nn.hashrng`` (typed JAX keys and raw ``uint32[2]`` keys work too). For a dense kernel ``[in, out]``
fan_in = in, fan_out = out; for a conv kernel ``[kh, kw, cin, cout]`` fan_in = kh*kw*cin,
fan_out = kh*kw*cout.

Names:
* ``"he_normal"`` / ``"he_uniform"`` (Kaiming, gain sqrt(2), fan_in),
* ``"glorot_normal"`` / ``"glorot_uniform"`` (Xavier, fan_in + fan_out),
* ``"lecun_normal"``,
* ``"torch"``: PyTorch's default for ``nn.Linear`` / ``nn.Conv2d`` (kaiming_uniform with a = sqrt(5),
  i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)); biases use the same bound),
* ``"zeros"``.
Normal variants are plain (not truncated) normals.
"""
from __future__ import annotations

import math

import jax.numpy as jnp

from arj.nn import hashrng

__all__ = ["get_initializer", "bias_initializer", "INITIALIZERS"]


def _he_normal(k, shape, fan_in, fan_out):
    return hashrng.normal(k, shape) * math.sqrt(2.0 / fan_in)


def _he_uniform(k, shape, fan_in, fan_out):
    b = math.sqrt(6.0 / fan_in)
    return hashrng.uniform(k, shape, minval=-b, maxval=b)


def _glorot_normal(k, shape, fan_in, fan_out):
    return hashrng.normal(k, shape) * math.sqrt(2.0 / (fan_in + fan_out))


def _glorot_uniform(k, shape, fan_in, fan_out):
    b = math.sqrt(6.0 / (fan_in + fan_out))
    return hashrng.uniform(k, shape, minval=-b, maxval=b)


def _lecun_normal(k, shape, fan_in, fan_out):
    return hashrng.normal(k, shape) * math.sqrt(1.0 / fan_in)


def _torch(k, shape, fan_in, fan_out):
    b = 1.0 / math.sqrt(fan_in)
    return hashrng.uniform(k, shape, minval=-b, maxval=b)


def _zeros(k, shape, fan_in, fan_out):
    return jnp.zeros(shape, jnp.float32)


INITIALIZERS = {"he_normal": _he_normal, "he_uniform": _he_uniform, "glorot_normal": _glorot_normal,
                "glorot_uniform": _glorot_uniform, "lecun_normal": _lecun_normal, "torch": _torch,
                "zeros": _zeros}


def get_initializer(name: str):
    """The kernel initialiser called ``name`` (see the module docstring); ``ValueError`` if unknown."""
    if name not in INITIALIZERS:
        raise ValueError(f"init: unknown initialiser {name!r}; expected one of {sorted(INITIALIZERS)}")
    return INITIALIZERS[name]


def bias_initializer(name: str):
    """Bias initialiser matching kernel initialiser ``name``: PyTorch's uniform bound for ``"torch"``,
    zeros otherwise. Signature ``(key, shape, fan_in, fan_out) -> array``."""
    get_initializer(name)
    return _torch if name == "torch" else _zeros
