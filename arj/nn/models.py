"""Layer 0: models built from ``arj.nn.layers``: an MLP, a CNN regressor (4 conv + fully connected, in the
style of C2F's network) and a UNet. Each returns a ``Layer`` (``init``, ``apply``) pair; see
``arj.nn.layers`` for the calling convention (NHWC images, float32).

Output heads for uncertainty methods: ``outputs`` is the size of one prediction; ``heteroscedastic=True``
doubles it (mean and raw variance per output) and ``heads=M`` (MIMO) multiplies it by M, so the final
dense layer has ``outputs * (2 if heteroscedastic else 1) * heads`` units, laid out as
``[heads, 2 or 1, outputs]`` when reshaped (``arj.uq`` relies on that layout). MIMO's M input heads are the
M inputs concatenated along the last (feature / channel) axis; the input width is taken from the input
shape at ``init``, so nothing else changes.
"""
from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp

from arj.nn import hashrng
from arj.nn.layers import (Activation, Conv, ConvTranspose, Dense, Dropout, Flatten, Layer, MaxPool,
                           Upsample, norm_layer, serial)

__all__ = ["mlp", "cnn_regressor", "unet", "head_size"]


def head_size(outputs: int, heteroscedastic: bool = False, heads: int = 1) -> int:
    """Units of the final layer: ``outputs * (2 if heteroscedastic else 1) * heads``."""
    if int(outputs) < 1 or int(heads) < 1:
        raise ValueError(f"outputs/heads: expected positive ints, got outputs={outputs}, heads={heads}")
    return int(outputs) * (2 if heteroscedastic else 1) * int(heads)


def _check_rate(dropout):
    if dropout is not None and not (0.0 <= float(dropout) < 1.0):
        raise ValueError(f"dropout: expected None or a drop probability in [0, 1), got {dropout}")


def mlp(outputs: int, hidden: Sequence[int] = (50, 50), activation: str = "relu", dropout: float | None = None,
        init: str = "torch", heteroscedastic: bool = False, heads: int = 1) -> Layer:
    """Multi-layer perceptron ``[B, F] -> [B, head_size(outputs, heteroscedastic, heads)]``.

    ``hidden``: widths of the hidden layers, each followed by ``activation`` and, if ``dropout`` is not None,
    a dropout layer with that default drop rate (overridable at call time by ``dropout_rate``)."""
    _check_rate(dropout)
    layers = []
    for h in hidden:
        layers += [Dense(int(h), init=init), Activation(activation)]
        if dropout is not None:
            layers.append(Dropout(dropout))
    layers.append(Dense(head_size(outputs, heteroscedastic, heads), init=init))
    return serial(*layers)


def cnn_regressor(outputs: int, channels: Sequence[int] = (32, 64, 128, 256), kernel: int = 3, strides: int = 2,
                  fc: Sequence[int] = (256,), activation: str = "relu", norm: str | None = None,
                  groups: int = 8, dropout: float | None = None, init: str = "he_normal",
                  heteroscedastic: bool = False, heads: int = 1) -> Layer:
    """Image regressor ``[B, H, W, C] -> [B, head_size(outputs, heteroscedastic, heads)]``: one strided
    ``Conv`` (+ optional norm) + activation per entry of ``channels`` (4 by default, as C2F's network),
    flatten, hidden dense layers ``fc``, final dense. With ``dropout`` not None, a dropout layer follows
    every hidden layer (conv and dense). For MIMO, feed ``C * heads`` input channels."""
    _check_rate(dropout)
    layers = []
    for c in channels:
        layers += [Conv(int(c), kernel, strides, "SAME", init=init), *norm_layer(norm, groups),
                   Activation(activation)]
        if dropout is not None:
            layers.append(Dropout(dropout))
    layers.append(Flatten())
    for h in fc:
        layers += [Dense(int(h), init=init), Activation(activation)]
        if dropout is not None:
            layers.append(Dropout(dropout))
    layers.append(Dense(head_size(outputs, heteroscedastic, heads), init=init))
    return serial(*layers)


def _block(width, convs, kernel, activation, norm, groups, init, dropout):
    layers = []
    for _ in range(convs):
        layers += [Conv(width, kernel, 1, "SAME", init=init), *norm_layer(norm, groups), Activation(activation)]
    if dropout is not None:
        layers.append(Dropout(dropout))
    return serial(*layers)


def unet(out_channels: int, widths: Sequence[int] = (16, 32, 64), convs_per_level: int = 2, kernel: int = 3,
         activation: str = "relu", norm: str | None = "group", groups: int = 8, up: str = "transpose",
         dropout: float | None = None, init: str = "he_normal") -> Layer:
    """UNet ``[B, H, W, C] -> [B, H, W, out_channels]`` (e.g. partial -> full heightmaps).

    ``widths[i]`` is the channel count at level i; there are ``len(widths) - 1`` 2x max-pool downsamplings
    (H and W must be divisible by ``2 ** (len(widths) - 1)``), each mirrored by a 2x upsampling (``up`` =
    "transpose" for a learned transposed conv, "nearest" for nearest-neighbour + conv), skip concatenation
    and a conv block; a final 1x1 conv maps to ``out_channels`` (linear output). ``norm``: None, "layer"
    or "group" (``groups`` must divide every width)."""
    widths = tuple(int(w) for w in widths)
    if len(widths) < 1 or min(widths) < 1:
        raise ValueError(f"widths: expected a non-empty sequence of positive ints, got {widths!r}")
    if up not in ("transpose", "nearest"):
        raise ValueError(f"up: expected 'transpose' or 'nearest', got {up!r}")
    _check_rate(dropout)
    depth = len(widths) - 1
    enc = [_block(w, convs_per_level, kernel, activation, norm, groups, init, dropout) for w in widths]
    pool = MaxPool(2)
    ups, dec = [], []
    for lvl in range(depth - 1, -1, -1):
        w = widths[lvl]
        ups.append(ConvTranspose(w, 2, 2, init=init) if up == "transpose"
                   else serial(Upsample(2), Conv(w, kernel, 1, "SAME", init=init)))
        dec.append(_block(w, convs_per_level, kernel, activation, norm, groups, init, dropout))
    final = Conv(int(out_channels), 1, 1, "SAME", init=init)

    def init_fn(key, input_shape):
        shape = tuple(input_shape)
        if len(shape) != 4:
            raise ValueError(f"unet: expected an NHWC input shape, got {input_shape!r}")
        f = 2 ** depth
        if shape[1] % f or shape[2] % f:
            raise ValueError(f"input_shape: H and W ({shape[1]}, {shape[2]}) must be divisible by {f} "
                             f"for {depth} downsamplings")
        ks = hashrng.split(key, 2 * depth + len(widths) + 1)
        params = {"enc": [], "up": [], "dec": []}
        skips = []
        i = 0
        for lvl, blk in enumerate(enc):
            shape, p = blk.init(ks[i], shape)
            i += 1
            params["enc"].append(p)
            if lvl < depth:
                skips.append(shape)
                shape, _ = pool.init(None, shape)
        for u, blk in zip(ups, dec):
            shape, p = u.init(ks[i], shape)
            params["up"].append(p)
            skip = skips.pop()
            shape = shape[:-1] + (shape[-1] + skip[-1],)
            shape, p = blk.init(ks[i + 1], shape)
            params["dec"].append(p)
            i += 2
        shape, params["final"] = final.init(ks[i], shape)
        return shape, params

    def apply_fn(params, x, *, key=None, **kw):
        def k(i):
            return None if key is None else hashrng.fold_in(key, i)
        skips = []
        for lvl, (blk, p) in enumerate(zip(enc, params["enc"])):
            x = blk.apply(p, x, key=k(lvl), **kw)
            if lvl < depth:
                skips.append(x)
                x = pool.apply((), x)
        for j, (u, blk, pu, pd) in enumerate(zip(ups, dec, params["up"], params["dec"])):
            x = u.apply(pu, x)
            x = jnp.concatenate([x, skips.pop()], axis=-1)
            x = blk.apply(pd, x, key=k(100 + j), **kw)
        return final.apply(params["final"], x)

    return Layer(init_fn, apply_fn)
