"""Layer 1 perception: FFT yaw search over all angles at once, and rigid planar alignment of heightmaps.

The thesis (Section 5.1.2) aligns a live scene to the demonstration by rotating the live object crop in 1 deg
steps and cross-correlating it with the demo crop, one angle after the other. Here the demo never changes, so
its rotated copies are computed ONCE (a ``DemoBank``) and every live crop is matched against all of them in one
vmapped FFT cross-correlation. The search has three stages:

1. **Coarse, all angles.** The demo crop is rotated to every bank angle (default 360 angles at 1 deg over the
   full -180..180 range) with Keys cubic interpolation (not bilinear, whose smoothing varies with the angle and
   biases the search toward 0 and 90 deg), block-averaged to a coarse grid (~32 x 32 cells) and stored as FFT
   spectra. A live crop costs one forward FFT plus a batched inverse FFT over all angles; the normalised
   correlation peak per angle is the score curve ``scores``. A parabola through the best angle and its two
   neighbours, and through the correlation peak, gives a sub-degree, sub-cell starting pose.
2. **Refinement.** A coarse-to-fine inverse-compositional Gauss-Newton fit (Lucas-Kanade) of yaw and
   translation on a small image pyramid up to full resolution, with cubic resampling of the live crop and robust
   (Huber) weights against holes and dropped cells. Its resolution is continuous (far below 0.1 deg and
   0.1 cell); its fixed iteration count keeps it jittable.
3. **Confidence.** The runner-up (the best coarse angle at least ``separation_deg`` from the best) is refined
   too, and the better refined pose wins. ``confidence = (S1 - S2) / max(G, CONFIDENCE_FLOOR, 2 (1 - S1))`` clipped to
   [0, 1], with S1, S2 the refined scores of winner and runner-up and G the same gap of the demo matched with
   itself (stored in the bank). It is near 0 when two well-separated angles match alike (a rotationally
   symmetric disk, a mug whose handle is hidden) and near 1 when the live match is as decisive as the demo's
   own shape allows (a drawer cabinet whose handles are its only asymmetry).

**Map search (clutter, docs/clutter.md).** With a ``mask`` of the object of interaction in ``h_demo``
(``component_mask``: the connected component under the start pose), ``make_align_bank`` builds a ``MapSearch``:
the masked demo crop (the rest at table height) is the template, the object's cells dilated by
``SUPPORT_MARGIN`` its support M. Instead of cropping the live map around all its object cells, the whole map
is searched: (1) a global stage cross-correlates the coarse rotated templates (every ``map_stride``-th bank
angle) with the whole coarse live map by FFT, scoring each placement by the Pearson correlation of template and
live map under M (three correlations: M T with L, M with L and with L^2), so a flat block or a tall can scores
~0 against a mug however high it is; (2) a local stage scores every bank angle at the best placement; (3) the
best angle, the runner-up angle (``separation_deg`` away) and the best placement elsewhere (at least
``MapSearch.exclusion`` away, any angle) are refined with support-weighted Gauss-Newton. ``confidence`` is as
above (its scale ``MapSearch.self_gap``), ``score`` the refined Pearson score (low: the object is not there),
``peak_ratio`` the rival placement's score over the best's (near 1: a second identical object). Without a mask
the window search runs, numerically unchanged.

Conventions (docs/design.md): crops are heightmap windows, column = +x, row = +y, heights in meters. Angles are
counter-clockwise positive in the (x = column, y = row) plane, which is the world yaw about +z. Only names ending
in ``_deg`` hold degrees.

Entry points:

* ``estimate_yaw(demo, live)`` / ``make_demo_bank(demo)`` + ``estimate_yaw_with_bank(bank, live)`` on crops.
* ``align(h_demo, h_live, spec)`` on whole maps / ``make_align_bank(h_demo, spec)`` + ``align_with_bank(bank,
  h_live)``, and the jitted batched ``align_batch(bank, h_lives)``; ``make_align_bank(..., mask=...)`` for the map
  search, ``component_mask(h, spec, xy)`` for the click-free mask.

Bad input: when the inputs are concrete arrays, empty maps (no object cell), shape mismatches and NaN/inf raise
``ValueError``. Inside ``jax.jit`` / ``jax.vmap`` the values are traced and cannot raise: there non-finite cells
are read as 0 (unseen), and the result's ``valid`` flag is False when an input held non-finite values or no
object cell (then ``T`` is the identity, ``confidence`` 0 and the angle 0).
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from arj.geometry import DEFAULT_OBJECT_THRESHOLD, HeightmapSpec, cell_centers, is_concrete, matmul, planar_pose

__all__ = [
    "YawEstimate", "Alignment", "DemoBank", "AlignBank", "MapSearch", "SEARCHES",
    "make_demo_bank", "estimate_yaw_with_bank", "estimate_yaw",
    "make_align_bank", "align_with_bank", "align", "align_batch", "component_mask",
    "rotate_image", "sample_cubic", "XLA_CPU_OPTIONS",
]

_EPS = 1e-12

# XLA:CPU's YNNPACK fusion turns reductions fed by the cubic-resampling gathers into slow loops (measured
# ~2x on the whole search); our top-level jitted entry points compile without it. JAX only accepts compiler
# options on a top-level jit, so under a caller's jit/vmap the same code runs through a plain jax.jit. If you
# wrap these functions in your own ``jax.jit`` on CPU, pass ``compiler_options=XLA_CPU_OPTIONS`` for speed.
XLA_CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


class _Jit:
    """A function jitted twice: with ``XLA_CPU_OPTIONS`` for top-level calls when the default backend is the
    CPU (built on first use, so importing arj.align does not initialise a backend), and plainly for calls
    made while a caller's jit/vmap is tracing (where JAX refuses compiler options)."""

    def __init__(self, fun, **kwargs):
        self.__wrapped__ = fun
        self._kwargs = kwargs
        self._top = None
        self._nested = jax.jit(fun, **kwargs)

    def _top_level(self):
        if self._top is None:
            opts = XLA_CPU_OPTIONS if jax.default_backend() == "cpu" else None
            self._top = jax.jit(self.__wrapped__, compiler_options=opts, **self._kwargs)
        return self._top

    def __call__(self, *args, **kwargs):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs))):
            return self._nested(*args, **kwargs)
        try:
            return self._top_level()(*args, **kwargs)
        except ValueError as err:      # concrete arguments, but called while a caller's jit is tracing
            if "compiler_options" not in str(err):
                raise
            return self._nested(*args, **kwargs)


def _jit(fun=None, **kwargs):
    """Decorator form of ``_Jit`` (``@_jit`` or ``@_jit(static_argnames=...)``)."""
    if fun is None:
        return partial(_jit, **kwargs)
    return _Jit(fun, **kwargs)


# ----------------------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------------------
class YawEstimate(NamedTuple):
    """Yaw of a live crop relative to a demo crop.

    Fields (scalars are float32 0-d arrays; batched under ``jax.vmap``):
      angle_deg: yaw of the live object relative to the demo object, degrees, CCW in the (x = column,
        y = row) plane, in [-180, 180).
      score: normalised cross-correlation in [0, 1] (heights are >= 0) of the live crop resampled at the
        estimated pose with the demo crop.
      confidence: in [0, 1]; low when two well-separated angles score alike (see the module docstring).
      angles_deg: float32[A] the bank's search angles (degrees).
      scores: float32[A] coarse normalised correlation peak at each search angle.
      shift_px: float32[2] = (sx, sy) in crop cells (x = column, y = row). With the crop centre
        ``c = ((W - 1) / 2, (H - 1) / 2)`` (pixel-index coordinates) and ``R`` the rotation by ``angle_deg``:
        ``live(c + R @ (p - c) + shift_px) ~= demo(p)`` for every cell position ``p = (col, row)``.
      valid: bool; False when inputs held NaN/inf or no object cell (only reachable under jit/vmap).
    """

    angle_deg: jax.Array
    score: jax.Array
    confidence: jax.Array
    angles_deg: jax.Array
    scores: jax.Array
    shift_px: jax.Array
    valid: jax.Array


class Alignment(NamedTuple):
    """Rigid planar demo-to-live transform of the object.

    Fields:
      T: float32[4, 4] world pose with ``p_live = T @ p_demo`` for points fixed to the object (homogeneous,
        world frame). Its rotation is ``rot_z(dyaw)``; its translation is ``(dx, dy, 0)``.
      dx, dy: meters, the translation part of ``T``: where the world ORIGIN goes under the object motion, i.e.
        ``dx, dy = c_live - R @ c_demo`` for any matching pair of object points; NOT the displacement of the
        object's centre (that is ``T @ c_demo - c_demo``).
      dyaw_deg: yaw of ``T`` in degrees, CCW about +z, in [-180, 180).
      score, confidence, angles_deg, scores, valid: as in ``YawEstimate``. With the map search (a bank made
        with a ``mask``): ``score`` is the normalised correlation over the template's support (the object's
        cells, dilated) at the refined pose, and ``scores`` / ``angles_deg`` the coarse score curve at the best
        placement over the map search's angles.
      peak_ratio: float32, map search only (0 for the window search): refined score of the best placement
        whose centre is at least ``MapSearch.exclusion`` from the best one's, over the best one's score --
        near 1 when a second identical object lies on the table, 0 when no other placement is possible.
    """

    T: jax.Array
    dx: jax.Array
    dy: jax.Array
    dyaw_deg: jax.Array
    score: jax.Array
    confidence: jax.Array
    angles_deg: jax.Array
    scores: jax.Array
    valid: jax.Array
    peak_ratio: jax.Array = 0.0


@partial(jax.tree_util.register_dataclass,
         data_fields=["coarse_fft", "coarse_norm", "angles_deg", "templates", "jacobians", "demo_full", "self_gap"],
         meta_fields=["crop_shape", "full_circle", "threshold", "separation_deg", "iterations", "blur_px"])
@dataclasses.dataclass(frozen=True)
class DemoBank:
    """Everything about one demo crop that the yaw search reuses for every live crop (a pytree).

    Data (float32 unless said; ``A`` angles, ``n`` the padded square size, ``m = n / f`` the coarse size):
      coarse_fft: complex64[A, m, m // 2 + 1] conjugated rfft2 of the coarse rotated demo copies.
      coarse_norm: [A] their L2 norms.
      angles_deg: [A] the search angles (degrees).
      templates: tuple of [n / g, n / g] blurred demo images, coarse pyramid level first (g = 4, 2, 1).
      jacobians: tuple of [(n / g)^2, 3] inverse-compositional Jacobians (d/dyaw, d/dx, d/dy) per level.
      demo_full: [n, n] the zero-padded demo crop.
      self_gap: scalar, the demo matched against itself: refined best score minus refined runner-up score
        (how decisive the demo's own shape is; the scale of ``confidence``).
    Static (hashable, part of the tree structure): ``crop_shape`` (H, W) of the crops it accepts,
    ``full_circle``, ``threshold`` (m), ``separation_deg``, ``iterations`` per pyramid level.
    """

    coarse_fft: jax.Array
    coarse_norm: jax.Array
    angles_deg: jax.Array
    templates: tuple
    jacobians: tuple
    demo_full: jax.Array
    self_gap: jax.Array
    crop_shape: tuple
    full_circle: bool
    threshold: float
    separation_deg: float
    iterations: tuple
    blur_px: tuple


SEARCHES = ("window", "map")   # make_align_bank(search=...)


@partial(jax.tree_util.register_dataclass,
         data_fields=["g_fft", "g_stats", "g_angles_deg", "l_mt", "l_m", "l_stats", "support", "self_gap",
                      "exclusion"],
         meta_fields=["factor", "pad", "coarse_shape", "local_factor"])
@dataclasses.dataclass(frozen=True)
class MapSearch:
    """What the map search (``make_align_bank(mask=...)``) reuses for every live map (a pytree).

    The template is the masked demo crop T, its support M the object's cells dilated by ``SUPPORT_MARGIN``
    (0..1 after rotation). Scores are the weighted Pearson correlation of T and the live map L under M.
    Data (``G`` global angles, ``A`` bank angles, ``(P, Q)`` the zero-padded coarse map size, ``m`` the
    bank's coarse side):
      g_fft: complex64[2, G, P, Q // 2 + 1] conjugated rfft2 of the coarse rotated M * T and M (the latter
        correlated with L and with L^2), at every ``stride``-th bank angle: the global stage over the whole map.
      g_stats: float32[3, G] per global angle: sum M, mean of T under M, norm of (T - mean) under M.
      g_angles_deg: float32[G] the global stage's angles (degrees).
      l_mt, l_m: float32[A, m, m] M * T and M at every bank angle on the bank's coarse grid (the local stage:
        the score curve over all bank angles at the best placement); l_stats: float32[3, A] as ``g_stats``.
      support: float32[n, n] the support in the demo crop (1 inside), which weights the refinement and its score.
      self_gap: float32 scalar, ``DemoBank.self_gap`` measured with these scores (the scale of ``confidence``).
      exclusion: float32 scalar, global coarse cells: two placements closer than this are the same placement
        (half the object's radius, at least 2 coarse cells).
    Static: ``factor`` (full cells per global coarse cell), ``pad`` (P, Q), ``coarse_shape`` (rows, cols of the
    global coarse live map), ``local_factor`` (the bank's coarse factor).
    """

    g_fft: jax.Array
    g_stats: jax.Array
    g_angles_deg: jax.Array
    l_mt: jax.Array
    l_m: jax.Array
    l_stats: jax.Array
    support: jax.Array
    self_gap: jax.Array
    exclusion: jax.Array
    factor: int
    pad: tuple
    coarse_shape: tuple
    local_factor: int


@partial(jax.tree_util.register_dataclass, data_fields=["bank", "demo_center", "search"],
         meta_fields=["spec", "window"])
@dataclasses.dataclass(frozen=True)
class AlignBank:
    """A ``DemoBank`` of the demo map's object window plus where that window sits in the world.

    ``demo_center``: float32[2] world (x, y) in meters of the window's centre; ``window``: its size in cells
    (square, static); ``spec``: the ``HeightmapSpec`` both maps share (static); ``search``: None for the
    window search (crop each live map around its object cells' centroid: an object alone on the table) or a
    ``MapSearch`` (search the object's template over the whole live map: a cluttered table).
    """

    bank: DemoBank
    demo_center: jax.Array
    spec: HeightmapSpec
    window: int
    search: MapSearch | None = None


# ----------------------------------------------------------------------------------------------------------
# Image helpers (pure, jittable)
# ----------------------------------------------------------------------------------------------------------
def _keys_weights(t):
    """Keys cubic convolution kernel (a = -0.5) at offsets ``t`` (any shape)."""
    a = -0.5
    t = jnp.abs(t)
    t2, t3 = t * t, t * t * t
    near = (a + 2.0) * t3 - (a + 3.0) * t2 + 1.0
    far = a * t3 - 5.0 * a * t2 + 8.0 * a * t - 4.0 * a
    return jnp.where(t < 1.0, near, jnp.where(t < 2.0, far, 0.0))


def sample_cubic(img, xs, ys):
    """Keys-cubic interpolation of ``img`` float[H, W] at pixel-index coordinates ``xs`` (column) and ``ys``
    (row), float[...] of equal shape. Outside the image the signal is 0. Returns float32[...]."""
    img = jnp.asarray(img, jnp.float32)
    H, W = img.shape
    pad = 3
    padded = jnp.pad(img, pad)
    x0 = jnp.floor(xs)
    y0 = jnp.floor(ys)
    fx = xs - x0
    fy = ys - y0
    x0 = x0.astype(jnp.int32) + pad
    y0 = y0.astype(jnp.int32) + pad
    wx = [_keys_weights(fx - d) for d in (-1, 0, 1, 2)]
    wy = [_keys_weights(fy - d) for d in (-1, 0, 1, 2)]
    out = jnp.zeros(xs.shape, jnp.float32)
    for a, dy in enumerate((-1, 0, 1, 2)):
        yi = jnp.clip(y0 + dy, 0, H + 2 * pad - 1)
        row = jnp.zeros(xs.shape, jnp.float32)
        for b, dx in enumerate((-1, 0, 1, 2)):
            xi = jnp.clip(x0 + dx, 0, W + 2 * pad - 1)
            row = row + padded[yi, xi] * wx[b]
        out = out + row * wy[a]
    return out


def _grid(n):
    """(px, py) float32[n, n]: cell positions relative to the centre (n - 1) / 2 (x = column, y = row)."""
    c = (n - 1) / 2.0
    r = jnp.arange(n, dtype=jnp.float32) - c
    return jnp.broadcast_to(r[None, :], (n, n)), jnp.broadcast_to(r[:, None], (n, n))


def _warp(img, theta, tx, ty):
    """``out(p) = img(c + R(theta) (p - c) + t)`` for a square image float[n, n] (cubic, zero outside)."""
    n = img.shape[0]
    c = (n - 1) / 2.0
    px, py = _grid(n)
    cs, sn = jnp.cos(theta), jnp.sin(theta)
    return sample_cubic(img, c + cs * px - sn * py + tx, c + sn * px + cs * py + ty)


def rotate_image(img, angle):
    """Rotate a square image float[n, n] by ``angle`` radians CCW (x = column, y = row) about its centre
    ``((n - 1) / 2, (n - 1) / 2)``: ``out(c + R p) = img(c + p)``. Keys cubic, zero outside. float32[n, n]."""
    return _rotate(img, angle)


def _rotate(img, angle):
    n = img.shape[0]
    c = (n - 1) / 2.0
    px, py = _grid(n)
    cs, sn = jnp.cos(angle), jnp.sin(angle)
    # out(q) = img(c + R(-angle) (q - c))
    return sample_cubic(img, c + cs * px + sn * py, c - sn * px + cs * py)


def _downsample(img, f):
    """Block mean by an integer factor ``f`` over the last two axes (sizes divisible by f)."""
    if f == 1:
        return img
    *lead, H, W = img.shape
    return img.reshape(*lead, H // f, f, W // f, f).mean(axis=(-3, -1))


def _gauss_matrix(n, sigma):
    """[n, n] row-normalised Gaussian blur matrix (zero boundary), numpy float32."""
    i = np.arange(n)
    k = np.exp(-0.5 * ((i[:, None] - i[None, :]) / sigma) ** 2)
    k[np.abs(i[:, None] - i[None, :]) > 4 * sigma] = 0.0
    k /= k.sum(axis=1, keepdims=True)
    return k.astype(np.float32)


def _blur(img, sigma):
    if sigma <= 0:
        return img
    G = jnp.asarray(_gauss_matrix(img.shape[-1], sigma))
    return matmul(matmul(G, img), G.T)


def _grad(img):
    """Central-difference gradient (d/dx along columns, d/dy along rows), zero-padded borders."""
    p = jnp.pad(img, 1)
    gx = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    gy = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    return gx, gy


# ----------------------------------------------------------------------------------------------------------
# Bank construction
# ----------------------------------------------------------------------------------------------------------
_BLUR_PX = 1.0  # Gaussian sigma (cells of each pyramid level) that widens the Gauss-Newton basin


def _pow2_factor(n, target):
    f = 1
    while f * 2 <= max(1, n // target) and n % (f * 2) == 0:
        f *= 2
    return f


def _levels(n):
    """Pyramid factors, coarse first, each dividing n and keeping >= 24 cells."""
    return tuple(g for g in (4, 2, 1) if n % g == 0 and n // g >= 24) or (1,)


def _support(a, threshold):
    """Object cells for sizing (numpy, eager): above ``threshold`` with >= 3 such 8-neighbours, so that
    isolated noise spikes on the table do not inflate the window."""
    m = a > threshold
    p = np.pad(m, 1).astype(np.int32)
    nb = sum(p[1 + dy:p.shape[0] - 1 + dy, 1 + dx:p.shape[1] - 1 + dx]
             for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx)
    core = m & (nb >= 3)
    return core if core.any() else m


def _auto_size(shape, demo, threshold):
    """Square working size (multiple of 8): the crop's larger side, grown when the demo object's support
    (cells above ``threshold``) reaches further than the inscribed circle from the crop centre."""
    H, W = shape
    need = max(H, W)
    if demo is not None:
        rows, cols = np.nonzero(_support(np.asarray(demo), threshold))
        if rows.size:
            r = np.sqrt(((cols - (W - 1) / 2.0) ** 2 + (rows - (H - 1) / 2.0) ** 2).max())
            need = max(need, int(math.ceil(2 * r + 8)))
    else:
        need = int(math.ceil(math.hypot(H, W))) + 4
    return int(8 * math.ceil(need / 8))


def _pad_square(img, n):
    """Zero-pad float[H, W] to [n, n]; returns (padded, (ox, oy)) with the crop at column ox, row oy."""
    H, W = img.shape
    oy, ox = (n - H) // 2, (n - W) // 2
    return jnp.pad(img, ((oy, n - H - oy), (ox, n - W - ox))), (ox, oy)


def _check_crop(name, x, threshold):
    """Eager checks of a concrete crop; returns it as float32 numpy."""
    a = np.asarray(x)
    if a.ndim != 2 or min(a.shape) < 4:
        raise ValueError(f"{name}.shape={a.shape}: expected a 2-D heightmap crop of at least 4 x 4 cells")
    if not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name}.dtype={a.dtype}: expected a float heightmap in meters")
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"{name} holds {int(bad.sum())} NaN/inf cells: expected finite heights in meters "
                         "(mark unseen cells as 0)")
    if not (a > threshold).any():
        raise ValueError(f"{name} has no object cell above threshold={threshold} m (max height "
                         f"{float(a.max()):.4g} m): nothing to align")
    return a.astype(np.float32)


def _bank_angles(n_angles, max_angle_deg):
    full = math.isclose(float(max_angle_deg), 180.0)
    if full:
        return -180.0 + np.arange(n_angles) * (360.0 / n_angles), True
    return np.linspace(-max_angle_deg, max_angle_deg, n_angles), False


@_jit(static_argnames=("f", "levels", "blurs"))
def _build_bank_arrays(demo_p, angles_rad, *, f, levels, blurs):
    def coarse_one(a):
        return _downsample(_rotate(demo_p, a), f)

    coarse = jax.lax.map(coarse_one, angles_rad, batch_size=24)          # [A, m, m]
    coarse_fft = jnp.conj(jnp.fft.rfft2(coarse))
    coarse_norm = jnp.sqrt(jnp.sum(coarse * coarse, axis=(1, 2)))
    templates, jacobians = [], []
    for g, b in zip(levels, blurs):
        T = _blur(_downsample(demo_p, g), b)
        gx, gy = _grad(T)
        px, py = _grid(T.shape[0])
        J = jnp.stack([gy * px - gx * py, gx, gy], axis=-1).reshape(-1, 3)
        templates.append(T)
        jacobians.append(J)
    return coarse_fft, coarse_norm, tuple(templates), tuple(jacobians)


def make_demo_bank(demo, *, n_angles: int = 360, max_angle_deg: float = 180.0, size: int | None = None,
                   coarse_size: int = 32, threshold: float = DEFAULT_OBJECT_THRESHOLD,
                   separation_deg: float = 30.0, iterations: tuple | None = None,
                   blur_px: tuple | None = None) -> DemoBank:
    """Precompute the rotated-demo bank for ``estimate_yaw_with_bank`` (once per demo).

    Args:
      demo: float[H, W] demo object crop, heights in meters (>= 0, 0 = table or unseen).
      n_angles: number of search angles A. Over the full circle (``max_angle_deg == 180``) they are
        ``-180 + k * 360 / A``; otherwise ``linspace(-max_angle_deg, max_angle_deg, A)``.
      max_angle_deg: half-width of the yaw search range in degrees (180 = full circle).
      size: square working size in cells (multiple of 8, >= max(H, W)); default: the larger side, grown so
        the demo object (cells above ``threshold``) can rotate without leaving the window.
      coarse_size: the coarse all-angle stage works on ~``coarse_size`` x ``coarse_size`` block means.
      threshold: m; cells above it are object (only for the eager checks and the default size).
      separation_deg: two angles at least this far apart count as "well separated" for ``confidence``.
      iterations: Gauss-Newton iterations per pyramid level (coarse first); default 5 per level, 3 at full
        resolution. The pyramid has factors (4, 2, 1) where a level keeps >= 24 cells.
      blur_px: Gaussian sigma (cells of each level) applied to demo and live before the refinement;
        default 1.0 per level.
    Returns:
      a ``DemoBank`` pytree (``vmap`` over a stack of banks works too, with equal static fields).
    Raises:
      ValueError for a non-2-D, non-finite or empty (no object) concrete demo, or bad arguments.
    """
    if not isinstance(n_angles, (int, np.integer)) or n_angles < 8:
        raise ValueError(f"n_angles={n_angles!r}: expected an integer >= 8")
    if not (0.0 < float(max_angle_deg) <= 180.0):
        raise ValueError(f"max_angle_deg={max_angle_deg!r}: expected a half-range in (0, 180] degrees")
    if is_concrete(demo):
        demo = _check_crop("demo", demo, threshold)
        concrete = demo
    else:
        demo = jnp.asarray(demo, jnp.float32)
        if demo.ndim != 2:
            raise ValueError(f"demo.shape={tuple(demo.shape)}: expected a 2-D heightmap crop")
        concrete = None
    H, W = demo.shape
    n = _auto_size((H, W), concrete, threshold) if size is None else int(size)
    if n % 8 or n < max(H, W):
        raise ValueError(f"size={size!r}: expected a multiple of 8 that is >= the crop's larger side {max(H, W)}")
    demo = jnp.where(jnp.isfinite(demo), jnp.asarray(demo, jnp.float32), 0.0)
    demo_p, _ = _pad_square(demo, n)
    f = _pow2_factor(n, coarse_size)
    levels = _levels(n)
    if iterations is None:
        iterations = tuple(3 if g == 1 else 5 for g in levels)
    iterations = tuple(int(i) for i in iterations)
    if len(iterations) != len(levels) or min(iterations) < 0:
        raise ValueError(f"iterations={iterations!r}: expected {len(levels)} non-negative counts "
                         f"(pyramid factors {levels})")
    if blur_px is None:
        blur_px = tuple(_BLUR_PX for _ in levels)
    blur_px = tuple(float(b) for b in blur_px)
    if len(blur_px) != len(levels) or min(blur_px) < 0:
        raise ValueError(f"blur_px={blur_px!r}: expected {len(levels)} non-negative Gaussian sigmas (cells)")
    angles_deg, full = _bank_angles(int(n_angles), float(max_angle_deg))
    cf, cn, templates, jacobians = _build_bank_arrays(demo_p, jnp.asarray(np.deg2rad(angles_deg), jnp.float32),
                                                      f=f, levels=levels, blurs=blur_px)
    bank = DemoBank(coarse_fft=cf, coarse_norm=cn, angles_deg=jnp.asarray(angles_deg, jnp.float32),
                    templates=templates, jacobians=jacobians, demo_full=demo_p, self_gap=jnp.float32(1.0),
                    crop_shape=(int(H), int(W)), full_circle=bool(full), threshold=float(threshold),
                    separation_deg=float(separation_deg), iterations=iterations, blur_px=blur_px)
    return dataclasses.replace(bank, self_gap=_self_gap(bank, demo_p))


# ----------------------------------------------------------------------------------------------------------
# Estimation core (jittable, vmappable)
# ----------------------------------------------------------------------------------------------------------
def _parabola_offset(ym, y0, yp):
    """Vertex offset in (-0.5, 0.5) of the parabola through (-1, ym), (0, y0), (1, yp); 0 if not a peak."""
    den = ym - 2.0 * y0 + yp
    off = jnp.where(den < 0, 0.5 * (ym - yp) / jnp.where(den < 0, den, -1.0), 0.0)
    return jnp.clip(off, -0.5, 0.5)


def _wrap_deg(a):
    return (a + 180.0) % 360.0 - 180.0


def _coarse(bank: DemoBank, live_p):
    """All-angle stage. Returns (scores [A], candidates [2, 3]): the score curve and the starting poses
    (theta rad, tx, ty full-res cells) of the best angle and of the runner-up, the best angle at least
    ``separation_deg`` away from it (the one a symmetric object confuses with the best)."""
    A, m = bank.coarse_fft.shape[0], bank.coarse_fft.shape[1]
    n = live_p.shape[0]
    f = n // m
    lc = _downsample(live_p, f)
    L = jnp.fft.rfft2(lc)
    C = jnp.fft.irfft2(bank.coarse_fft * L[None], s=(m, m))                 # [A, m, m]
    Cf = C.reshape(A, -1)
    idx = jnp.argmax(Cf, axis=1)
    peak = jnp.take_along_axis(Cf, idx[:, None], axis=1)[:, 0]
    lnorm = jnp.sqrt(jnp.sum(lc * lc))
    scores = peak / (lnorm * bank.coarse_norm + _EPS)
    k1 = jnp.argmax(scores)
    dist = jnp.abs(_wrap_deg(bank.angles_deg - bank.angles_deg[k1]))
    far = dist >= bank.separation_deg
    k2 = jnp.where(jnp.any(far), jnp.argmax(jnp.where(far, scores, -jnp.inf)), k1)
    step = (bank.angles_deg[1] - bank.angles_deg[0])

    def start(k):
        if bank.full_circle:
            km, kp = (k - 1) % A, (k + 1) % A
            off = _parabola_offset(scores[km], scores[k], scores[kp])
        else:
            km, kp = jnp.maximum(k - 1, 0), jnp.minimum(k + 1, A - 1)
            off = jnp.where((k > 0) & (k < A - 1), _parabola_offset(scores[km], scores[k], scores[kp]), 0.0)
        theta0 = jnp.deg2rad(bank.angles_deg[k] + off * step)
        # sub-cell correlation peak of angle k (circular)
        Ck = C[k]
        iy, ix = idx[k] // m, idx[k] % m
        oy = _parabola_offset(Ck[(iy - 1) % m, ix], Ck[iy, ix], Ck[(iy + 1) % m, ix])
        ox = _parabola_offset(Ck[iy, (ix - 1) % m], Ck[iy, ix], Ck[iy, (ix + 1) % m])
        sx = ((ix + m // 2) % m - m // 2) + ox
        sy = ((iy + m // 2) % m - m // 2) + oy
        return jnp.stack([theta0, sx * f, sy * f])

    return scores, jnp.stack([start(k1), start(k2)])


CONFIDENCE_FLOOR = 0.005  # score gap below which a shape counts as symmetric whatever its demo says


def _coarse_confidence(bank: DemoBank, scores):
    """Score-curve confidence ``(S1 - S2) / max(S1 - median, 0.05 S1)`` of the coarse stage (S2: best score at
    least ``separation_deg`` from the best), and the coarse gap S1 - S2."""
    return _curve_confidence(bank.angles_deg, scores, bank.separation_deg)


def _curve_confidence(angles_deg, scores, separation_deg):
    """``_coarse_confidence`` of a score curve ``scores`` [A] over ``angles_deg`` [A]."""
    k1 = jnp.argmax(scores)
    far = jnp.abs(_wrap_deg(angles_deg - angles_deg[k1])) >= separation_deg
    s1 = scores[k1]
    s2 = jnp.where(jnp.any(far), jnp.max(jnp.where(far, scores, -jnp.inf)), jnp.min(scores))
    den = jnp.maximum(jnp.maximum(s1 - jnp.median(scores), 0.05 * s1), _EPS)
    return jnp.clip((s1 - s2) / den, 0.0, 1.0), s1 - s2


def _confidence(bank: DemoBank, s_best, s_other, collapsed, scores):
    """See ``_confidence_refined``; when the refined runner-up converged onto the winner (``collapsed``: no
    rival pose at full resolution), the coarse score-curve confidence is used instead."""
    return jnp.where(collapsed, _coarse_confidence(bank, scores)[0], _confidence_refined(bank, s_best, s_other))


def _confidence_refined(bank: DemoBank, s_best, s_other):
    """``(S1 - S2) / max(G, CONFIDENCE_FLOOR, 2 (1 - S1))`` clipped to [0, 1]: S1 the refined score of the
    chosen pose, S2 that of the refined runner-up (best angle >= ``separation_deg`` away), G the same gap of the
    demo matched against itself (``bank.self_gap``). So 1 means "as decisive as the demo's own shape allows"
    (a drawer cabinet, nearly 180-deg symmetric but for its handles, scores like a mug), while a gap that is
    small against the floor or against the live crop's own mismatch 1 - S1 (noise, holes) gives ~0: a disk,
    a mug whose handle is hidden."""
    den = jnp.maximum(jnp.maximum(bank.self_gap, CONFIDENCE_FLOOR), 2.0 * (1.0 - s_best))
    return jnp.clip((s_best - s_other) / den, 0.0, 1.0)


def _gauss_newton_level(T, J, I, theta, tx, ty, iters, W=None):
    """Inverse-compositional Gauss-Newton of (theta, tx, ty) on one level (t in this level's cells).

    Returns (theta, tx, ty, Iw) with ``Iw`` the live image resampled at the returned pose. The resampled
    image travels in the loop carry on purpose: as a loop value it is materialised once, whereas XLA:CPU
    would otherwise re-evaluate the 16-tap cubic gather inside every reduction that reads it (~5x slower).
    ``W``: None, or float [n, n] weights in the template frame (the map search's support: cells outside the
    object's dilated mask, where distractors may stand, do not count).
    """
    Jt = J.T                                                                   # [3, N]
    Wf = None if W is None else W.reshape(-1)

    def body(_, state):
        theta, tx, ty, Iw = state
        r = (Iw - T).reshape(-1)
        if Wf is not None:
            r = r * Wf
        # Huber weights, scale from the mean absolute residual of the non-empty cells
        a = jnp.abs(r)
        scale = 1.5 * jnp.sum(a) / (jnp.sum(a > 0) + 1.0) + 1e-6
        w = jnp.where(a <= scale, 1.0, scale / (a + _EPS))
        if Wf is not None:
            w = w * Wf
        Jw = Jt * w[None]
        Hm = matmul(Jw, J)
        g = matmul(Jw, r)
        Hm = Hm + (1e-6 * jnp.trace(Hm) + _EPS) * jnp.eye(3, dtype=Hm.dtype)
        d = jnp.linalg.solve(Hm, g)
        theta_new = theta - d[0]
        cs, sn = jnp.cos(theta_new), jnp.sin(theta_new)
        tx_new = tx - (cs * d[1] - sn * d[2])
        ty_new = ty - (sn * d[1] + cs * d[2])
        ok = jnp.all(jnp.isfinite(d))
        theta, tx, ty = (jnp.where(ok, theta_new, theta), jnp.where(ok, tx_new, tx), jnp.where(ok, ty_new, ty))
        return theta, tx, ty, _warp(I, theta, tx, ty)

    return jax.lax.fori_loop(0, iters, body, (theta, tx, ty, _warp(I, theta, tx, ty)))


def _refine(bank: DemoBank, live_p, start, support=None):
    """Coarse-to-fine Gauss-Newton from ``start`` = (theta, tx, ty); returns (theta, tx, ty, score) with the
    normalised correlation at the refined pose on the full-resolution (lightly blurred) crops. ``support``:
    None, or float [n, n] (the map search's support in the demo crop): residuals and the score count only
    there."""
    n = live_p.shape[0]
    theta, tx, ty = start[0], start[1], start[2]
    W = None
    for T, J, iters, b in zip(bank.templates, bank.jacobians, bank.iterations, bank.blur_px):
        g = n // T.shape[0]
        I = _blur(_downsample(live_p, g), b)
        W = None if support is None else (_downsample(support, g) > 0).astype(jnp.float32)
        theta, tx_g, ty_g, Iw = _gauss_newton_level(T, J, I, theta, tx / g, ty / g, iters, W)
        tx, ty = tx_g * g, ty_g * g
    if W is None:
        score = jnp.sum(Iw * T) / (jnp.sqrt(jnp.sum(Iw * Iw) * jnp.sum(T * T)) + _EPS)
    else:   # the weighted Pearson correlation under the support (the map search's score)
        w = jnp.maximum(jnp.sum(W), 1.0)
        di, dt = Iw - jnp.sum(W * Iw) / w, T - jnp.sum(W * T) / w
        vt = jnp.sum(W * dt * dt)
        vi = jnp.maximum(jnp.sum(W * di * di), _SCORE_FLOOR * vt)
        score = jnp.sum(W * di * dt) / (jnp.sqrt(vi * vt) + _EPS)
    return jnp.stack([theta, tx, ty, score])


def _estimate_padded(bank: DemoBank, live_p):
    """Core on a padded square live crop [n, n] (finite). Returns (theta rad, tx, ty full cells about the
    padded centre, score, runner-up score, collapsed (runner-up refined onto the winner), scores).

    Both the best coarse angle and the runner-up (best at >= ``separation_deg`` from it) are refined at full
    resolution; the better refined pose wins, and ``_confidence`` compares the two refined scores, so fine
    detail the coarse grid averages away (a drawer's handles, a mug's handle) decides near-symmetric cases."""
    scores, starts = _coarse(bank, live_p)
    refined = jax.vmap(lambda s0: _refine(bank, live_p, s0))(starts)           # [2, 4]
    best = jnp.where(refined[1, 3] > refined[0, 3], 1, 0)
    theta, tx, ty, score = refined[best, 0], refined[best, 1], refined[best, 2], refined[best, 3]
    # the runner-up's refinement may slide into the winner's basin: then there is no rival pose
    collapsed = jnp.abs(_wrap_deg(jnp.rad2deg(refined[1, 0] - refined[0, 0]))) < 0.5 * bank.separation_deg
    return theta, tx, ty, score, refined[1 - best, 3], collapsed, scores


@jax.jit
def _self_gap(bank, demo_p):
    """Refined best minus refined runner-up score of the demo matched against itself (>= 0)."""
    _, _, _, s_best, s_other, collapsed, scores = _estimate_padded(bank, demo_p)
    return jnp.where(collapsed, _coarse_confidence(bank, scores)[1], jnp.maximum(s_best - s_other, 0.0))


def _sanitize(x, threshold):
    x = jnp.asarray(x, jnp.float32)
    finite = jnp.all(jnp.isfinite(x))
    x = jnp.where(jnp.isfinite(x), x, 0.0)
    return x, finite & jnp.any(x > threshold)


def estimate_yaw_with_bank(bank: DemoBank, live) -> YawEstimate:
    """Yaw (and sub-cell shift) of a live crop relative to the bank's demo crop.

    Args:
      bank: from ``make_demo_bank(demo)``.
      live: float[H, W] live object crop (same shape as the demo crop), heights in meters.
    Returns:
      ``YawEstimate`` (see its docstring for the exact meaning of ``angle_deg`` and ``shift_px``).
    Jittable and vmappable (``jax.vmap(estimate_yaw_with_bank, (None, 0))(bank, lives)``). Concrete bad input
    raises ValueError; traced input gets the ``valid`` flag instead.
    """
    if is_concrete(live):
        live = _check_crop("live", live, bank.threshold)
    live = jnp.asarray(live)
    if tuple(live.shape) != tuple(bank.crop_shape):
        raise ValueError(f"live.shape={tuple(live.shape)}: expected the demo crop's shape {tuple(bank.crop_shape)}")
    return _estimate_yaw_jit(bank, live)


@_jit
def _estimate_yaw_jit(bank, live):
    live, valid = _sanitize(live, bank.threshold)
    n = bank.demo_full.shape[0]
    live_p, (ox, oy) = _pad_square(live, n)
    theta, tx, ty, score, s_other, collapsed, scores = _estimate_padded(bank, live_p)
    conf = _confidence(bank, score, s_other, collapsed, scores)
    # shift about the ORIGINAL crop centre: t = t' + (I - R) d, d = c' - o - c
    H, W = bank.crop_shape
    dx_, dy_ = (n - 1) / 2.0 - ox - (W - 1) / 2.0, (n - 1) / 2.0 - oy - (H - 1) / 2.0
    cs, sn = jnp.cos(theta), jnp.sin(theta)
    sx = tx + dx_ - (cs * dx_ - sn * dy_)
    sy = ty + dy_ - (sn * dx_ + cs * dy_)
    angle = _wrap_deg(jnp.rad2deg(theta))
    zero = jnp.zeros((), jnp.float32)
    return YawEstimate(angle_deg=jnp.where(valid, angle, zero), score=jnp.where(valid, score, zero),
                       confidence=jnp.where(valid, conf, zero), angles_deg=bank.angles_deg,
                       scores=jnp.where(valid, scores, 0.0),
                       shift_px=jnp.where(valid, jnp.stack([sx, sy]), 0.0), valid=valid)


def estimate_yaw(demo, live, **bank_kwargs) -> YawEstimate:
    """Yaw of the live object relative to the demo object, from two heightmap crops.

    Args:
      demo, live: float[H, W] crops of the same shape, heights in meters (0 = table or unseen), the object
        roughly centred (rotation is about the crop centre; the residual shift is estimated too).
      **bank_kwargs: passed to ``make_demo_bank`` (``n_angles``, ``max_angle_deg``, ``size``, ...).
    Returns:
      ``YawEstimate(angle_deg, score, confidence, angles_deg, scores, shift_px, valid)``: ``angle_deg`` CCW in
      the (x = column, y = row) plane, so ``live ~= demo rotated by angle_deg`` (then shifted by ``shift_px``).
    Raises:
      ValueError: shapes differ, an input is not 2-D, holds NaN/inf, or has no object cell.
    For many live crops of one demo, build the bank once with ``make_demo_bank`` and call
    ``estimate_yaw_with_bank`` (jit/vmap-able).
    """
    if tuple(np.shape(demo)) != tuple(np.shape(live)):
        raise ValueError(f"demo.shape={tuple(np.shape(demo))} and live.shape={tuple(np.shape(live))}: "
                         "expected crops of the same shape")
    bank = make_demo_bank(demo, **bank_kwargs)
    return estimate_yaw_with_bank(bank, live)


# ----------------------------------------------------------------------------------------------------------
# Whole-map alignment
# ----------------------------------------------------------------------------------------------------------
def _check_map(name, h, spec):
    if not isinstance(spec, HeightmapSpec):
        raise ValueError(f"spec={spec!r}: expected a HeightmapSpec")
    shape = tuple(np.shape(h))
    if shape != spec.shape:
        raise ValueError(f"{name}.shape={shape}: expected spec.shape={spec.shape} (rows, cols)")


def _window_start(h, window, threshold):
    """Integer (row0, col0) of the ``window``-cell square centred on the object mask centroid; the map
    centre when there is no object cell."""
    rows, cols = h.shape
    mask = (h > threshold).astype(jnp.float32)
    cnt = jnp.sum(mask)
    r = jnp.arange(rows, dtype=jnp.float32)
    c = jnp.arange(cols, dtype=jnp.float32)
    cy = jnp.where(cnt > 0, jnp.sum(mask * r[:, None]) / jnp.maximum(cnt, 1.0), (rows - 1) / 2.0)
    cx = jnp.where(cnt > 0, jnp.sum(mask * c[None, :]) / jnp.maximum(cnt, 1.0), (cols - 1) / 2.0)
    r0 = jnp.round(cy - (window - 1) / 2.0).astype(jnp.int32)
    c0 = jnp.round(cx - (window - 1) / 2.0).astype(jnp.int32)
    return r0, c0


def _window(h, r0, c0, window):
    padded = jnp.pad(h, window)
    return jax.lax.dynamic_slice(padded, (r0 + window, c0 + window), (window, window))


def _window_center(spec, r0, c0, window):
    """World (x, y) m of the window centre (cell-index centre (window - 1) / 2)."""
    x = spec.x_min + (c0.astype(jnp.float32) + window / 2.0) * spec.pixel_size
    y = spec.y_min + (r0.astype(jnp.float32) + window / 2.0) * spec.pixel_size
    return jnp.stack([x, y])


def _auto_window(h, threshold):
    rows, cols = np.nonzero(_support(h, threshold))
    cy, cx = rows.mean(), cols.mean()
    r = np.sqrt(((rows - cy) ** 2 + (cols - cx) ** 2).max()) + 1.0
    # room for the object at any yaw, a live centroid shifted by occlusion, and zero margins for the FFT
    return int(8 * math.ceil((2.0 * r * 1.15 + 12) / 8))


def make_align_bank(h_demo, spec: HeightmapSpec, *, window: int | None = None,
                    threshold: float = DEFAULT_OBJECT_THRESHOLD, mask=None, search: str | None = None,
                    map_stride: int = 2, **bank_kwargs) -> AlignBank:
    """Precompute everything ``align_with_bank`` needs from the demo map (once per demo).

    Args:
      h_demo: float[rows, cols] demo heightmap (``spec.shape``), meters; must hold an object.
      spec: the ``HeightmapSpec`` of both maps.
      window: square crop size in cells (multiple of 8) used for both maps; default from the demo object's
        extent (its diameter * 1.15 + 12 cells, rounded up to a multiple of 8).
      threshold: m; cells higher than this are object (mask for cropping).
      mask: None, or bool[rows, cols] the object of interaction in ``h_demo`` (e.g. ``component_mask``): the
        template is ``h_demo`` inside the mask and the table height (0) outside it.
      search: ``"window"`` (the default without ``mask``: each live map is cropped around the centroid of all
        its object cells -- right for an object alone on the table; exactly the search of earlier versions) or
        ``"map"`` (the default with ``mask``: the template, at every ``map_stride``-th bank angle, is
        cross-correlated with the whole live map by FFT, normalised by the live energy under its support, so
        other objects compete only through their shape; the best placement, the runner-up angle there and the
        best placement elsewhere are refined -- see ``Alignment.peak_ratio``). ``"map"`` without a mask uses
        every object cell of ``h_demo``.
      map_stride: the map search's angles are every ``map_stride``-th bank angle (2: every 2 deg by default).
      **bank_kwargs: passed to ``make_demo_bank`` (``n_angles``, ``max_angle_deg``, ...).
    Raises:
      ValueError for a shape mismatch, NaN/inf or an empty demo (concrete inputs), a mask that is not a
      bool[rows, cols] covering an object cell, or a bad ``search`` / ``map_stride``.
    """
    _check_map("h_demo", h_demo, spec)
    search = ("window" if mask is None else "map") if search is None else search
    if search not in SEARCHES:
        raise ValueError(f"search={search!r}: expected one of {list(SEARCHES)}")
    if isinstance(map_stride, bool) or not isinstance(map_stride, (int, np.integer)) or map_stride < 1:
        raise ValueError(f"map_stride={map_stride!r}: expected a positive integer (every k-th bank angle)")
    if mask is not None or search == "map":
        if not is_concrete(h_demo, mask):
            raise ValueError("make_align_bank with a mask or search='map' needs concrete arrays (build the bank "
                             "outside jit)")
        hd = _check_crop("h_demo", h_demo, threshold)
        if mask is None:
            mask = hd > threshold
        mask = np.asarray(mask)
        if mask.shape != spec.shape or mask.dtype != bool:
            raise ValueError(f"mask.shape={mask.shape}, dtype={mask.dtype}: expected bool{list(spec.shape)} "
                             "(the object of interaction in h_demo)")
        mask = mask & (hd > threshold)
        if not mask.any():
            raise ValueError(f"mask covers no object cell of h_demo (above threshold={threshold} m): expected "
                             "the object of interaction's cells")
        h_demo = np.where(mask, hd, 0.0).astype(np.float32)
    if is_concrete(h_demo):
        hd = _check_crop("h_demo", h_demo, threshold)
        if window is None:
            window = _auto_window(hd, threshold)
    elif window is None:
        window = int(8 * math.ceil(min(max(spec.shape), 128) / 8))
    window = int(window)
    if window % 8 or window < 16:
        raise ValueError(f"window={window!r}: expected a multiple of 8 cells >= 16")
    hd = jnp.asarray(h_demo, jnp.float32)
    hd = jnp.where(jnp.isfinite(hd), hd, 0.0)
    r0, c0 = _window_start(hd, window, threshold)
    crop = _window(hd, r0, c0, window)
    bank = make_demo_bank(crop, size=window, threshold=threshold, **bank_kwargs)
    ms = None
    if search == "map":
        ms = _make_map_search(bank, np.asarray(hd) > threshold, int(r0), int(c0), spec, int(map_stride))
    return AlignBank(bank=bank, demo_center=_window_center(spec, r0, c0, window), spec=spec, window=window,
                     search=ms)


SUPPORT_MARGIN = 0.006   # m: the map search's support is the object's mask dilated by this (>= 2 cells)
_SCORE_FLOOR = 0.05      # live energy under the support counts as at least this fraction of the template's


def _dilate_np(m, k):
    if k <= 0:
        return m
    p = np.pad(m, k)
    out = np.zeros_like(m)
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            out |= p[k + dy:k + dy + m.shape[0], k + dx:k + dx + m.shape[1]]
    return out


def _stats(mt, m):
    """(sum M, mean of T under M, norm of T - mean under M) per leading index of M * T and M [..., a, b]."""
    w = jnp.sum(m, axis=(-2, -1))
    t = jnp.where(m > 0, mt / jnp.maximum(m, _EPS), 0.0)
    mu = jnp.sum(mt, axis=(-2, -1)) / jnp.maximum(w, _EPS)
    var = jnp.sum(m * (t - mu[..., None, None]) ** 2, axis=(-2, -1))
    return jnp.stack([w, mu, jnp.sqrt(var)])


@_jit(static_argnames=("f", "fl", "P", "Q"))
def _build_map_arrays(demo_p, support_p, g_rad, l_rad, *, f, fl, P, Q):
    def one(a, g):
        m = jnp.clip(_downsample(_rotate(support_p, a), g), 0.0, 1.0)
        return _downsample(_rotate(demo_p, a), g) * m, m

    MT, M = jax.lax.map(lambda a: one(a, f), g_rad, batch_size=24)            # [G, mg, mg]
    mg = MT.shape[-1]
    pad = ((0, 0), (0, P - mg), (0, Q - mg))
    g_fft = jnp.conj(jnp.fft.rfft2(jnp.stack([jnp.pad(MT, pad), jnp.pad(M, pad)])))
    LMT, LM = jax.lax.map(lambda a: one(a, fl), l_rad, batch_size=24)          # [A, m, m]
    return g_fft, _stats(MT, M), LMT, LM, _stats(LMT, LM)


def _make_map_search(bank: DemoBank, obj, r0: int, c0: int, spec: HeightmapSpec, stride: int) -> MapSearch:
    """The ``MapSearch`` of a bank built on a masked demo crop (``obj``: bool[rows, cols] the template's object
    cells in the demo map; the crop's top-left at row ``r0``, column ``c0``)."""
    n = bank.demo_full.shape[0]
    k = max(2, int(math.ceil(SUPPORT_MARGIN / spec.pixel_size - 1e-9)))
    sup = np.pad(_dilate_np(obj, k), n)[r0 + n:r0 + 2 * n, c0 + n:c0 + 2 * n].astype(np.float32)
    f = _pow2_factor(n, 24)
    fl = n // bank.coarse_fft.shape[1]
    mg = n // f
    rows, cols = spec.shape
    Rc, Cc = -(-rows // f), -(-cols // f)
    P, Q = 8 * math.ceil((Rc + mg) / 8), 8 * math.ceil((Cc + mg) / 8)
    ang = np.asarray(bank.angles_deg)
    g_fft, g_stats, l_mt, l_m, l_stats = _build_map_arrays(
        bank.demo_full, jnp.asarray(sup), jnp.asarray(np.deg2rad(ang[::stride]), jnp.float32),
        jnp.asarray(np.deg2rad(ang), jnp.float32), f=f, fl=fl, P=P, Q=Q)
    ys, xs = np.nonzero(obj)
    radius = float(np.sqrt(((ys - ys.mean()) ** 2 + (xs - xs.mean()) ** 2).max()))   # cells
    ms = MapSearch(g_fft=g_fft, g_stats=g_stats, g_angles_deg=jnp.asarray(ang[::stride], jnp.float32), l_mt=l_mt,
                   l_m=l_m, l_stats=l_stats, support=jnp.asarray(sup), self_gap=jnp.float32(1.0),
                   exclusion=jnp.float32(max(0.5 * radius / f, 2.0)), factor=int(f), pad=(int(P), int(Q)),
                   coarse_shape=(int(Rc), int(Cc)), local_factor=int(fl))
    half = (n - 1) / 2.0
    gap = _map_self_gap(bank, ms, bank.demo_full, jnp.float32(half), jnp.float32(half))
    return dataclasses.replace(ms, self_gap=gap)


@_jit
def _map_self_gap(bank: DemoBank, ms: MapSearch, demo_p, cr, cc):
    """The demo crop matched against itself with the map search's scores: refined best minus refined
    runner-up (best angle >= ``separation_deg`` away), as ``DemoBank.self_gap``."""
    S, rr, cc_ = _local_curve(bank, ms, demo_p, cr, cc, 1)
    curve = jnp.max(S, axis=1)
    a1 = jnp.argmax(curve)
    sep = jnp.abs(_wrap_deg(bank.angles_deg - bank.angles_deg[a1])) >= bank.separation_deg
    a2 = jnp.where(jnp.any(sep), jnp.argmax(jnp.where(sep, curve, -jnp.inf)), a1)
    n = demo_p.shape[0]
    half = (n - 1) / 2.0
    starts = jnp.stack([jnp.stack([jnp.deg2rad(bank.angles_deg[a]), cc_[jnp.argmax(S[a])] - half,
                                   rr[jnp.argmax(S[a])] - half]) for a in (a1, a2)])
    ref = jax.vmap(lambda st: _refine(bank, demo_p, st, ms.support))(starts)
    b = jnp.where(ref[1, 3] > ref[0, 3], 1, 0)
    collapsed = jnp.abs(_wrap_deg(jnp.rad2deg(ref[1, 0] - ref[0, 0]))) < 0.5 * bank.separation_deg
    return jnp.where(collapsed, _curve_confidence(bank.angles_deg, curve, bank.separation_deg)[1],
                     jnp.maximum(ref[b, 3] - ref[1 - b, 3], 0.0))


def _chunk(A, most=12):
    return max(c for c in range(1, most + 1) if A % c == 0)


def _pearson(s_mtl, s_ml, s_ml2, stats):
    """Weighted Pearson correlation from the sums under M of M T L, M L and M L^2 and the template's
    ``stats`` (sum M, mean, norm; broadcast against the sums). The live spread counts as at least
    ``_SCORE_FLOOR`` of the template's, so a flat or empty patch scores ~0, not 0 / 0."""
    w, mu, tn = stats[0], stats[1], stats[2]
    num = s_mtl - mu * s_ml
    var = s_ml2 - s_ml * s_ml / jnp.maximum(w, _EPS)
    return num / (tn * jnp.sqrt(jnp.maximum(var, _SCORE_FLOOR * tn * tn)) + _EPS)


def _map_stage(ms: MapSearch, h):
    """The global stage over the whole map ``h`` [rows, cols] (finite): per template offset the best score
    over the global angles. Returns (best [P, Q] (-1 where the template's centre is off the map), arg [P, Q]
    int32 its global angle index, u_r [P], u_c [Q] the signed template offsets in global coarse cells)."""
    f, (P, Q), (Rc, Cc) = ms.factor, ms.pad, ms.coarse_shape
    G = ms.g_fft.shape[1]
    rows, cols = h.shape
    Lc = _downsample(jnp.pad(h, ((0, Rc * f - rows), (0, Cc * f - cols))), f)
    Lp = jnp.pad(Lc, ((0, P - Rc), (0, Q - Cc)))
    FL, FL2 = jnp.fft.rfft2(Lp), jnp.fft.rfft2(Lp * Lp)
    c = _chunk(G)

    def body(carry, xs):
        best, arg = carry
        fmt, fm, st, ia = xs
        s_mtl = jnp.fft.irfft2(fmt * FL[None], s=(P, Q))
        s_ml = jnp.fft.irfft2(fm * FL[None], s=(P, Q))
        s_ml2 = jnp.fft.irfft2(fm * FL2[None], s=(P, Q))
        S = _pearson(s_mtl, s_ml, s_ml2, st[:, :, None, None])
        k = jnp.argmax(S, axis=0)
        smax = jnp.max(S, axis=0)
        upd = smax > best
        return (jnp.where(upd, smax, best), jnp.where(upd, ia[k], arg)), None

    Qh = ms.g_fft.shape[-1]
    xs = (ms.g_fft[0].reshape(G // c, c, P, Qh), ms.g_fft[1].reshape(G // c, c, P, Qh),
          jnp.moveaxis(ms.g_stats.reshape(3, G // c, c), 1, 0), jnp.arange(G, dtype=jnp.int32).reshape(G // c, c))
    (best, arg), _ = jax.lax.scan(body, (jnp.full((P, Q), -1.0, jnp.float32), jnp.zeros((P, Q), jnp.int32)), xs)
    mg = _global_side(ms)
    ir, ic = jnp.arange(P), jnp.arange(Q)
    u_r = jnp.where(ir <= P - mg, ir, ir - P)
    u_c = jnp.where(ic <= Q - mg, ic, ic - Q)
    cm = (mg - 1) / 2.0
    ok = ((u_r + cm >= 0) & (u_r + cm <= Rc - 1))[:, None] & ((u_c + cm >= 0) & (u_c + cm <= Cc - 1))[None, :]
    return jnp.where(ok, best, -1.0), arg, u_r, u_c


def _global_side(ms: MapSearch) -> int:
    """Side (global coarse cells) of the global stage's template: the window over ``factor``."""
    return ms.support.shape[0] // ms.factor


def _local_curve(bank: DemoBank, ms: MapSearch, h, cr, cc, q: int):
    """Scores float32[A, (2q+1)^2] at every bank angle of the template centred at the full-resolution index
    point (cr, cc) moved by -q..q cells of the bank's coarse grid in each direction; and the offsets (rows,
    cols) float32[(2q+1)^2] in full cells."""
    fl = ms.local_factor
    n = ms.support.shape[0]
    m = n // fl
    half = (n - 1) / 2.0
    r0 = jnp.round(cr - half).astype(jnp.int32) - q * fl
    c0 = jnp.round(cc - half).astype(jnp.int32) - q * fl
    big = n + 2 * q * fl
    padded = jnp.pad(h, big)
    crop = jax.lax.dynamic_slice(padded, (r0 + big, c0 + big), (big, big))
    L = _downsample(crop, fl)                                                  # [m + 2q, m + 2q]
    offs = [(a, b) for a in range(2 * q + 1) for b in range(2 * q + 1)]
    subs = jnp.stack([L[a:a + m, b:b + m] for a, b in offs])                  # [(2q+1)^2, m, m]
    hp = jax.lax.Precision.HIGHEST
    s_mtl = jnp.einsum("amn,pmn->ap", ms.l_mt, subs, precision=hp)
    s_ml = jnp.einsum("amn,pmn->ap", ms.l_m, subs, precision=hp)
    s_ml2 = jnp.einsum("amn,pmn->ap", ms.l_m, subs * subs, precision=hp)
    S = _pearson(s_mtl, s_ml, s_ml2, ms.l_stats[:, :, None])
    # centre of sub-window (a, b) in full-resolution index coordinates
    rr = (r0 + half).astype(jnp.float32) + jnp.asarray([a * fl for a, _ in offs], jnp.float32)
    ccs = (c0 + half).astype(jnp.float32) + jnp.asarray([b * fl for _, b in offs], jnp.float32)
    return S, rr, ccs


def _align_map_core(abank: AlignBank, h_live) -> Alignment:
    """The map search (see ``make_align_bank``): one live map [rows, cols] -> ``Alignment``."""
    spec, n, bank, ms = abank.spec, abank.window, abank.bank, abank.search
    h, valid = _sanitize(h_live, bank.threshold)
    best, arg, u_r, u_c = _map_stage(ms, h)
    Q = best.shape[1]
    f = ms.factor
    cm = (_global_side(ms) - 1) / 2.0
    k1 = jnp.argmax(best.reshape(-1))
    i1, j1 = k1 // Q, k1 % Q
    s1c = best[i1, j1]
    # the best placement elsewhere (centre at least `exclusion` coarse cells away), any angle
    d2 = (u_r[:, None] - u_r[i1]) ** 2 + (u_c[None, :] - u_c[j1]) ** 2
    far = (d2 >= ms.exclusion ** 2) & (best > 0)
    k3 = jnp.argmax(jnp.where(far, best, -1.0).reshape(-1))
    i3, j3 = k3 // Q, k3 % Q
    has_rival = jnp.any(far)
    s3c = jnp.where(has_rival, best[i3, j3], 0.0)

    def centre(ur, uc):     # full-resolution index coordinates (row, col) of the template centre
        return (ur + cm + 0.5) * f - 0.5, (uc + cm + 0.5) * f - 0.5

    # the local stage: every bank angle at the best placement, its best angle and the runner-up
    q = max(1, f // ms.local_factor)
    r1, c1 = centre(u_r[i1], u_c[j1])
    S, rr, cc_ = _local_curve(bank, ms, h, r1, c1, q)
    curve = jnp.max(S, axis=1)
    at = jnp.argmax(S, axis=1)
    a1 = jnp.argmax(curve)
    sep = jnp.abs(_wrap_deg(bank.angles_deg - bank.angles_deg[a1])) >= bank.separation_deg
    a2 = jnp.where(jnp.any(sep), jnp.argmax(jnp.where(sep, curve, -jnp.inf)), a1)
    # the rival gets the local stage too (the global stage's coarse angle can miss a small asymmetric part)
    S3, rr3, cc3 = _local_curve(bank, ms, h, *centre(u_r[i3], u_c[j3]), q)
    k3l = jnp.argmax(S3.reshape(-1))
    a3, p3 = k3l // S3.shape[1], k3l % S3.shape[1]
    ang = jnp.deg2rad(jnp.stack([bank.angles_deg[a1], bank.angles_deg[a2], bank.angles_deg[a3]]))
    cr = jnp.stack([rr[at[a1]], rr[at[a2]], rr3[p3]]).astype(jnp.float32)
    cc = jnp.stack([cc_[at[a1]], cc_[at[a2]], cc3[p3]]).astype(jnp.float32)
    half = (n - 1) / 2.0

    def refine_at(theta, r, c):
        r0 = jnp.round(r - half).astype(jnp.int32)
        c0 = jnp.round(c - half).astype(jnp.int32)
        crop = _window(h, r0, c0, n)
        start = jnp.stack([theta, c - (c0 + half), r - (r0 + half)])
        return _refine(bank, crop, start, ms.support), r0, c0

    ref, r0s, c0s = jax.vmap(refine_at)(ang, cr, cc)                           # [3, 4], [3], [3]
    b = jnp.where(ref[1, 3] > ref[0, 3], 1, 0)
    theta, tx, ty, score = ref[b, 0], ref[b, 1], ref[b, 2], ref[b, 3]
    s_other = ref[1 - b, 3]
    collapsed = jnp.abs(_wrap_deg(jnp.rad2deg(ref[1, 0] - ref[0, 0]))) < 0.5 * bank.separation_deg
    conf = _confidence(dataclasses.replace(bank, self_gap=ms.self_gap), score, s_other, collapsed, curve)
    # the rival's refined score; if its refinement slid onto the best placement, the coarse ratio stands
    pos = jnp.stack([r0s + half + ref[:, 2], c0s + half + ref[:, 1]], -1)       # refined centres (cells)
    slid = jnp.sum((pos[2] - pos[b]) ** 2) < (0.5 * ms.exclusion * f) ** 2
    # (a failed refinement of the rival must not hide it: the local stage's ratio is a floor)
    local_ratio = jnp.max(S3) / jnp.maximum(jnp.max(curve), _EPS)
    ratio = jnp.where(slid, s3c / jnp.maximum(s1c, _EPS), ref[2, 3] / jnp.maximum(score, _EPS))
    ratio = jnp.where(has_rival, jnp.maximum(jnp.maximum(ratio, local_ratio), 0.0), 0.0)
    valid = valid & (s1c > 0)
    return _alignment(abank, _window_center(spec, r0s[b], c0s[b], n), theta, tx, ty, score, conf, curve, valid,
                      ratio)


def component_mask(h, spec: HeightmapSpec, xy, threshold: float = DEFAULT_OBJECT_THRESHOLD):
    """bool[rows, cols]: the connected component (8-neighbour) of object cells (above ``threshold`` m) of the
    heightmap ``h`` float[rows, cols] (``spec.shape``, meters) that holds the cell under the world point
    ``xy`` = (x, y) m, or, when that cell is table, the object cell nearest to it -- the click-free mark of the
    object of interaction in a demo map (``xy``: the start pose's position, above the object). All False when
    the map has no object cell. Non-finite cells count as table. Jittable (one ``lax.while_loop`` of 3 x 3
    dilations); concrete bad input raises ValueError naming the argument."""
    _check_map("h", h, spec)
    if is_concrete(xy):
        a = np.asarray(xy, np.float64)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"xy={xy!r}: expected a finite world point (x, y) in meters")
    return _component(jnp.asarray(h, jnp.float32), jnp.asarray(xy, jnp.float32), spec, float(threshold))


@partial(jax.jit, static_argnums=(2, 3))
def _component(h, xy, spec, threshold):
    obj = jnp.isfinite(h) & (h > threshold)
    x, y = cell_centers(spec)
    d2 = (x[None, :] - xy[0]) ** 2 + (y[:, None] - xy[1]) ** 2
    k = jnp.argmin(jnp.where(obj, d2, jnp.inf).reshape(-1))
    seed = jnp.zeros(obj.size, bool).at[k].set(True).reshape(obj.shape) & obj

    def grow(state):
        m, _ = state
        g = jax.lax.reduce_window(m, False, jax.lax.bitwise_or, (3, 3), (1, 1), "SAME") & obj
        return g, jnp.any(g != m)

    m, _ = jax.lax.while_loop(lambda st: st[1], grow, (seed, jnp.any(seed)))
    return m


def _align_core(abank: AlignBank, h_live) -> Alignment:
    spec, window, bank = abank.spec, abank.window, abank.bank
    h, valid = _sanitize(h_live, bank.threshold)
    r0, c0 = _window_start(h, window, bank.threshold)
    crop = _window(h, r0, c0, window)
    theta, tx, ty, score, s_other, collapsed, scores = _estimate_padded(bank, crop)
    conf = _confidence(bank, score, s_other, collapsed, scores)
    return _alignment(abank, _window_center(spec, r0, c0, window), theta, tx, ty, score, conf, scores, valid,
                      jnp.zeros((), jnp.float32))


def _alignment(abank: AlignBank, c_live, theta, tx, ty, score, conf, curve, valid, ratio) -> Alignment:
    """The ``Alignment`` of an estimate in a live window centred at ``c_live`` (world x, y, m): yaw ``theta``
    (rad) and shift ``(tx, ty)`` (cells) of the demo template about its centre ``abank.demo_center``; every
    field zero where not ``valid``."""
    c_demo, px = abank.demo_center, abank.spec.pixel_size
    cs, sn = jnp.cos(theta), jnp.sin(theta)
    dx = c_live[0] + tx * px - (cs * c_demo[0] - sn * c_demo[1])
    dy = c_live[1] + ty * px - (sn * c_demo[0] + cs * c_demo[1])
    zero = jnp.zeros((), jnp.float32)
    theta = jnp.where(valid, theta, zero)
    dx, dy = jnp.where(valid, dx, zero), jnp.where(valid, dy, zero)
    return Alignment(T=planar_pose(dx, dy, theta), dx=dx, dy=dy, dyaw_deg=_wrap_deg(jnp.rad2deg(theta)),
                     score=jnp.where(valid, score, zero), confidence=jnp.where(valid, conf, zero),
                     angles_deg=abank.bank.angles_deg, scores=jnp.where(valid, curve, 0.0), valid=valid,
                     peak_ratio=jnp.where(valid, ratio, zero))


def _align_any(abank: AlignBank, h_live) -> Alignment:
    """The window search (``abank.search`` None, exactly as before the map search existed) or the map search."""
    return _align_core(abank, h_live) if abank.search is None else _align_map_core(abank, h_live)


_align_jit = _jit(_align_any)
_align_batch_jit = _jit(jax.vmap(_align_any, in_axes=(None, 0)))


def align_with_bank(abank: AlignBank, h_live) -> Alignment:
    """Align one live map to the bank's demo map. ``h_live``: float[rows, cols] (``spec.shape``), meters.

    Returns ``Alignment`` (world ``T`` with ``p_live = T @ p_demo``). Jitted; also works inside user
    ``jax.jit`` / ``jax.vmap`` (then bad values give ``valid = False`` instead of ValueError).
    """
    _check_map("h_live", h_live, abank.spec)
    if is_concrete(h_live):
        _check_crop("h_live", h_live, abank.bank.threshold)
    return _align_jit(abank, jnp.asarray(h_live, jnp.float32))


def align_batch(abank: AlignBank, h_lives) -> Alignment:
    """Jitted ``vmap`` of ``align_with_bank`` over live maps float[K, rows, cols]; every field gains a
    leading K axis. Bad maps are not raised on (one bad scene must not stop a batch): check ``valid``."""
    h_lives = jnp.asarray(h_lives, jnp.float32)
    if h_lives.ndim != 3 or tuple(h_lives.shape[1:]) != abank.spec.shape:
        raise ValueError(f"h_lives.shape={tuple(h_lives.shape)}: expected (K, {abank.spec.rows}, {abank.spec.cols})")
    return _align_batch_jit(abank, h_lives)


def align(h_demo, h_live, spec: HeightmapSpec, **kwargs) -> Alignment:
    """Rigid planar transform of the object from the demo map to the live map.

    Crops both maps to a fixed-size square window around their object-mask centroids, estimates yaw and a
    sub-cell translation (``estimate_yaw``'s search), and composes the world transform.

    Args:
      h_demo, h_live: float[rows, cols] heightmaps of ``spec`` (meters above the table; 0 = table/unseen).
      spec: their ``HeightmapSpec``.
      **kwargs: passed to ``make_align_bank`` (``window``, ``threshold``, ``n_angles``, ``max_angle_deg``, ``mask``
        for the map search among other objects...).
    Returns:
      ``Alignment(T, dx, dy, dyaw_deg, score, confidence, angles_deg, scores, valid, peak_ratio)`` with
      ``p_live = T @ p_demo`` (world frame, yaw CCW about +z) and ``(dx, dy)`` the translation part of ``T``
      (meters, the image of the world origin; see ``Alignment``).
    Raises:
      ValueError for a map whose shape is not ``spec.shape``, NaN/inf, or no object cell (concrete inputs).
    ``jax.vmap(lambda h: align(h_demo, h, spec))(h_lives)`` works (the demo bank is built once, unbatched);
    for repeated calls build ``make_align_bank`` once and use ``align_with_bank`` / ``align_batch``.
    """
    _check_map("h_live", h_live, spec)
    return align_with_bank(make_align_bank(h_demo, spec, **kwargs), h_live)
