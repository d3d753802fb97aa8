"""Layer 0: neural-network layers as ``(init, apply)`` pairs of pure functions over plain pytrees.

The style of ``jax.example_libraries.stax``:

* ``init(key, input_shape) -> (output_shape, params)``; ``input_shape`` is a tuple of positive ints with the
  batch first (``[B, F]`` for dense layers, ``[B, H, W, C]`` NHWC for images); ``params`` is a plain pytree
  (dicts / tuples of float32 arrays, ``()`` for parameter-free layers).
* ``apply(params, x, *, key=None, train=False, dropout_rate=None) -> y``. ``train=True`` switches dropout
  on (MC-dropout keeps it on at test time); ``key`` (an ``arj.nn.hashrng`` / JAX key) is needed only then;
  ``dropout_rate`` (a float or a TRACED scalar, the probability of DROPPING a unit) overrides each dropout
  layer's own rate, so a sweep can vmap over it.

Keys are split per layer inside ``serial``. All arrays are float32; layers broadcast over leading batch
axes only where stated.
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
from jax import lax

from arj.nn import hashrng
from arj.nn.init import bias_initializer, get_initializer

__all__ = ["Layer", "Dense", "Conv", "ConvTranspose", "Upsample", "MaxPool", "AvgPool", "Dropout",
           "Activation", "Relu", "Tanh", "Gelu", "Sigmoid", "Softplus", "LayerNorm", "GroupNorm", "Flatten",
           "Identity", "serial", "dropout", "ACTIVATIONS", "count_params"]

_DN = ("NHWC", "HWIO", "NHWC")


class Layer(NamedTuple):
    """A layer: ``init(key, input_shape) -> (output_shape, params)``, ``apply(params, x, **kw) -> y``."""
    init: Callable
    apply: Callable


def _check_shape(name, input_shape, ndim=None):
    shape = tuple(input_shape)
    if any((not isinstance(s, int)) or s < 1 for s in shape):
        raise ValueError(f"{name}: input_shape must be positive ints with the batch first, got {input_shape!r}")
    if ndim is not None and len(shape) != ndim:
        raise ValueError(f"{name}: expected a {ndim}-D input shape, got {input_shape!r}")
    return shape


def _out_shape(apply, params, input_shape):
    out = jax.eval_shape(lambda p, x: apply(p, x), params, jax.ShapeDtypeStruct(input_shape, jnp.float32))
    return tuple(out.shape)


def count_params(params) -> int:
    """Total number of scalars in a parameter pytree."""
    return int(sum(int(jnp.size(p)) for p in jax.tree_util.tree_leaves(params)))


# ----------------------------------------------------------------------------------------------- dense / conv

def Dense(out_features: int, init: str = "torch", use_bias: bool = True) -> Layer:
    """Fully connected layer over the last axis: ``[..., F] -> [..., out_features]``.
    Params ``{"w": [F, out], "b": [out]}``."""
    if int(out_features) < 1:
        raise ValueError(f"out_features: expected a positive int, got {out_features}")
    w_init, b_init = get_initializer(init), bias_initializer(init)

    def init_fn(key, input_shape):
        shape = _check_shape("Dense", input_shape)
        fan_in = shape[-1]
        k1, k2 = hashrng.split(key, 2)
        params = {"w": w_init(k1, (fan_in, out_features), fan_in, out_features)}
        if use_bias:
            params["b"] = b_init(k2, (out_features,), fan_in, out_features)
        return shape[:-1] + (out_features,), params

    def apply_fn(params, x, **kw):
        y = x @ params["w"]
        return y + params["b"] if use_bias else y

    return Layer(init_fn, apply_fn)


def _pair(v, name):
    if isinstance(v, int):
        return (v, v)
    v = tuple(v)
    if len(v) != 2 or any(int(a) < 1 for a in v):
        raise ValueError(f"{name}: expected an int or a pair of positive ints, got {v!r}")
    return tuple(int(a) for a in v)


def _conv_init(name, kernel, out_channels, init, use_bias, apply_fn):
    """The ``init_fn`` shared by ``Conv`` and ``ConvTranspose``: ``w`` [kh, kw, C, out] and ``b`` [out] drawn with
    ``init`` from fans kh * kw * C and kh * kw * out."""
    w_init, b_init = get_initializer(init), bias_initializer(init)

    def init_fn(key, input_shape):
        shape = _check_shape(name, input_shape, 4)
        cin = shape[-1]
        fan_in, fan_out = kernel[0] * kernel[1] * cin, kernel[0] * kernel[1] * out_channels
        k1, k2 = hashrng.split(key, 2)
        params = {"w": w_init(k1, kernel + (cin, out_channels), fan_in, fan_out)}
        if use_bias:
            params["b"] = b_init(k2, (out_channels,), fan_in, fan_out)
        return _out_shape(apply_fn, params, shape), params

    return init_fn


def Conv(out_channels: int, kernel=3, strides=1, padding: str = "SAME", init: str = "he_normal",
         use_bias: bool = True) -> Layer:
    """2-D convolution, NHWC: ``[B, H, W, C] -> [B, H', W', out_channels]`` (``padding`` "SAME" or "VALID";
    with SAME, H' = ceil(H / stride)). Params ``{"w": [kh, kw, C, out], "b": [out]}``."""
    kernel, strides = _pair(kernel, "kernel"), _pair(strides, "strides")
    if padding not in ("SAME", "VALID"):
        raise ValueError(f"padding: expected 'SAME' or 'VALID', got {padding!r}")

    def apply_fn(params, x, **kw):
        y = lax.conv_general_dilated(x, params["w"], strides, padding, dimension_numbers=_DN)
        return y + params["b"] if use_bias else y

    return Layer(_conv_init("Conv", kernel, out_channels, init, use_bias, apply_fn), apply_fn)


def ConvTranspose(out_channels: int, kernel=2, strides=2, padding: str = "SAME", init: str = "he_normal",
                  use_bias: bool = True) -> Layer:
    """Transposed 2-D convolution (learned upsampling), NHWC: ``[B, H, W, C] -> [B, H*s, W*s, out]`` with
    SAME padding. Params ``{"w": [kh, kw, C, out], "b": [out]}``."""
    kernel, strides = _pair(kernel, "kernel"), _pair(strides, "strides")

    def apply_fn(params, x, **kw):
        y = lax.conv_transpose(x, params["w"], strides, padding, dimension_numbers=_DN)
        return y + params["b"] if use_bias else y

    return Layer(_conv_init("ConvTranspose", kernel, out_channels, init, use_bias, apply_fn), apply_fn)


def Upsample(factor: int = 2) -> Layer:
    """Nearest-neighbour upsampling, NHWC: ``[B, H, W, C] -> [B, H*f, W*f, C]``. No params."""
    f = int(factor)
    if f < 1:
        raise ValueError(f"factor: expected a positive int, got {factor}")

    def apply_fn(params, x, **kw):
        return jnp.repeat(jnp.repeat(x, f, axis=-3), f, axis=-2)

    def init_fn(key, input_shape):
        shape = _check_shape("Upsample", input_shape, 4)
        return (shape[0], shape[1] * f, shape[2] * f, shape[3]), ()

    return Layer(init_fn, apply_fn)


def _pool(name, reducer, init_val, window, strides, padding, average):
    window = _pair(window, "window")
    strides = _pair(strides if strides is not None else window, "strides")
    if padding not in ("SAME", "VALID"):
        raise ValueError(f"padding: expected 'SAME' or 'VALID', got {padding!r}")
    dims, st = (1,) + window + (1,), (1,) + strides + (1,)

    def apply_fn(params, x, **kw):
        y = lax.reduce_window(x, init_val, reducer, dims, st, padding)
        if average:
            ones = jnp.ones(x.shape[:-1] + (1,), x.dtype)
            y = y / lax.reduce_window(ones, 0.0, lax.add, dims, st, padding)
        return y

    def init_fn(key, input_shape):
        shape = _check_shape(name, input_shape, 4)
        return _out_shape(apply_fn, (), shape), ()

    return Layer(init_fn, apply_fn)


def MaxPool(window=2, strides=None, padding: str = "VALID") -> Layer:
    """Max pooling over H, W (NHWC); ``strides`` defaults to ``window``. No params."""
    return _pool("MaxPool", lax.max, -jnp.inf, window, strides, padding, False)


def AvgPool(window=2, strides=None, padding: str = "VALID") -> Layer:
    """Average pooling over H, W (NHWC); with SAME padding the mean is over the valid cells. No params."""
    return _pool("AvgPool", lax.add, 0.0, window, strides, padding, True)


# ----------------------------------------------------------------------------------------------- dropout

def dropout(key, x, rate):
    """Inverted dropout: each element of ``x`` is zeroed with probability ``rate`` (the DROP probability; a
    float or traced scalar in [0, 1)) and the survivors scaled by 1 / (1 - rate). ``rate = 0`` is identity."""
    rate = jnp.asarray(rate, jnp.float32)
    keep = hashrng.uniform(key, x.shape) >= rate
    return jnp.where(keep, x / jnp.maximum(1.0 - rate, 1e-6), 0.0)


def Dropout(rate: float | None = None) -> Layer:
    """Dropout layer; ``rate`` is the probability of DROPPING a unit (unlike stax, where it is the keep
    rate). Active only when applied with ``train=True`` (and then needs ``key``); a call-time
    ``dropout_rate`` overrides ``rate``. ``rate=None`` means the rate must come at call time."""
    if rate is not None and not (0.0 <= float(rate) < 1.0):
        raise ValueError(f"rate: expected a drop probability in [0, 1), got {rate}")

    def init_fn(key, input_shape):
        return _check_shape("Dropout", input_shape), ()

    def apply_fn(params, x, *, key=None, train=False, dropout_rate=None, **kw):
        if not train:
            return x
        r = dropout_rate if dropout_rate is not None else rate
        if r is None:
            raise ValueError("dropout_rate: this Dropout layer has no rate; pass dropout_rate=... at call time")
        if key is None:
            raise ValueError("key: dropout with train=True needs a key")
        return dropout(key, x, r)

    return Layer(init_fn, apply_fn)


# ----------------------------------------------------------------------------------------------- activations

ACTIVATIONS = {
    "relu": jax.nn.relu, "tanh": jnp.tanh, "gelu": jax.nn.gelu, "sigmoid": jax.nn.sigmoid,
    "softplus": jax.nn.softplus, "elu": jax.nn.elu, "silu": jax.nn.silu,
    "leaky_relu": lambda x: jax.nn.leaky_relu(x, 0.01), "identity": lambda x: x,
}


def Activation(name: str) -> Layer:
    """Elementwise activation by name (keys of ``ACTIVATIONS``). No params."""
    if name not in ACTIVATIONS:
        raise ValueError(f"activation: unknown {name!r}; expected one of {sorted(ACTIVATIONS)}")
    fn = ACTIVATIONS[name]
    return Layer(lambda key, s: (_check_shape(name, s), ()), lambda p, x, **kw: fn(x))


def Relu():
    return Activation("relu")


def Tanh():
    return Activation("tanh")


def Gelu():
    return Activation("gelu")


def Sigmoid():
    return Activation("sigmoid")


def Softplus():
    return Activation("softplus")


def Identity() -> Layer:
    """Returns its input. No params."""
    return Activation("identity")


def Flatten() -> Layer:
    """``[B, ...] -> [B, prod(...)]``. No params."""
    def init_fn(key, input_shape):
        shape = _check_shape("Flatten", input_shape)
        n = 1
        for s in shape[1:]:
            n *= s
        return (shape[0], n), ()

    return Layer(init_fn, lambda p, x, **kw: x.reshape(x.shape[0], -1))


# ----------------------------------------------------------------------------------------------- norms

def LayerNorm(eps: float = 1e-5) -> Layer:
    """Layer normalisation over the last axis (features / channels) with learned ``scale`` and ``bias``
    (``[C]`` each). Stateless: identical in training and at test time."""
    def init_fn(key, input_shape):
        shape = _check_shape("LayerNorm", input_shape)
        c = shape[-1]
        return shape, {"scale": jnp.ones((c,), jnp.float32), "bias": jnp.zeros((c,), jnp.float32)}

    def apply_fn(params, x, **kw):
        mu = x.mean(-1, keepdims=True)
        var = ((x - mu) ** 2).mean(-1, keepdims=True)
        return (x - mu) * lax.rsqrt(var + eps) * params["scale"] + params["bias"]

    return Layer(init_fn, apply_fn)


def GroupNorm(groups: int = 8, eps: float = 1e-5) -> Layer:
    """Group normalisation of NHWC maps: channels split into ``groups`` (must divide C), each normalised over
    (H, W, C/groups); learned per-channel ``scale`` / ``bias``. Stateless."""
    g = int(groups)

    def init_fn(key, input_shape):
        shape = _check_shape("GroupNorm", input_shape, 4)
        c = shape[-1]
        if g < 1 or c % g:
            raise ValueError(f"groups: {groups} must be a positive divisor of the channel count {c}")
        return shape, {"scale": jnp.ones((c,), jnp.float32), "bias": jnp.zeros((c,), jnp.float32)}

    def apply_fn(params, x, **kw):
        b, h, w, c = x.shape[-4:]
        xg = x.reshape(x.shape[:-1] + (g, c // g))
        mu = xg.mean(axis=(-4, -3, -1), keepdims=True)
        var = ((xg - mu) ** 2).mean(axis=(-4, -3, -1), keepdims=True)
        xg = (xg - mu) * lax.rsqrt(var + eps)
        return xg.reshape(x.shape) * params["scale"] + params["bias"]

    return Layer(init_fn, apply_fn)


# ----------------------------------------------------------------------------------------------- combinators

def serial(*layers: Layer) -> Layer:
    """Layers applied in sequence. Params: a tuple with one entry per layer. Keys (init and dropout) are
    derived per layer by ``fold_in(key, index)``."""
    layers = tuple(layers)

    def init_fn(key, input_shape):
        params = []
        shape = tuple(input_shape)
        for i, layer in enumerate(layers):
            shape, p = layer.init(hashrng.fold_in(key, i), shape)
            params.append(p)
        return shape, tuple(params)

    def apply_fn(params, x, *, key=None, **kw):
        for i, (layer, p) in enumerate(zip(layers, params)):
            x = layer.apply(p, x, key=None if key is None else hashrng.fold_in(key, i), **kw)
        return x

    return Layer(init_fn, apply_fn)


def norm_layer(name: str | None, groups: int = 8) -> Sequence[Layer]:
    """``[]`` for None, ``[LayerNorm()]`` for "layer", ``[GroupNorm(groups)]`` for "group"."""
    if name is None or name == "none":
        return []
    if name == "layer":
        return [LayerNorm()]
    if name == "group":
        return [GroupNorm(groups)]
    raise ValueError(f"norm: expected None, 'layer' or 'group', got {name!r}")
