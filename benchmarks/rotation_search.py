"""Benchmark: yaw search over all angles, arj's vmapped FFT bank vs the thesis' SciPy loop.

Synthetic object crops (a mug-like ring with a handle, an L-shaped block with a post, a sloped kettle-like
ellipse with a spout), random yaw in [-180, 180) and sub-cell shifts, 1.5 mm height noise on both crops, and on
the live crop occluded holes (discs of unseen cells) and dropped cells. In ONE process:

(a) the thesis' method (Section 5.1.2): rotate the live crop in 1 deg steps with ``scipy.ndimage.rotate``,
    ``scipy.signal.correlate2d`` with the demo crop, argmax -- timed on a few angles, reported per angle;
(b) the same loop over all 360 angles with SciPy's FFT correlation (``scipy.signal.correlate(method='fft')``);
(c) ``arj.align.estimate_yaw_with_bank`` (jitted; the bank is built once per demo, timed separately).

Prints one JSON object last: top-level figures are n = 128 with 360 angles; n = 64 and 256 go in ``sizes``.
Timings are medians of several calls after compilation. ``--quick`` runs a tiny version.
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402

from arj.jaxcache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import scipy.ndimage  # noqa: E402
import scipy.signal  # noqa: E402

from arj.align import estimate_yaw_with_bank, make_demo_bank  # noqa: E402

NOISE_M = 0.0015


# ----------------------------------------------------------------------------------------------------------
# Synthetic shapes: height (m) as a function of object-frame coordinates (cells, x = column, y = row)
# ----------------------------------------------------------------------------------------------------------
def mug(x, y, s, rng):
    R = 28 * s * rng.uniform(0.9, 1.1)
    r = R - 5 * s
    rad = np.hypot(x, y)
    h = np.where(rad <= R, 0.01, 0.0)
    h = np.where((rad <= R) & (rad >= r), 0.09, h)
    hx, hr_out, hr_in = R + 3 * s, 10 * s, 6 * s
    hrad = np.hypot(x - hx, y)
    handle = (hrad <= hr_out) & (hrad >= hr_in) & (x > R - 1)
    return np.where(handle, 0.07, h)


def l_block(x, y, s, rng):
    a = rng.uniform(0.9, 1.1)
    x, y = x / a, y / a
    h = np.zeros_like(x)
    h = np.where((x >= -30 * s) & (x <= 12 * s) & (y >= -25 * s) & (y <= -10 * s), 0.04, h)
    h = np.where((x >= -30 * s) & (x <= -15 * s) & (y >= -25 * s) & (y <= 30 * s), 0.06, h)
    h = np.where(np.hypot(x - 12 * s, y - 18 * s) <= 7 * s, 0.03, h)
    return h


def kettle(x, y, s, rng):
    a, b = 34 * s * rng.uniform(0.9, 1.1), 20 * s
    inside = (x / a) ** 2 + (y / b) ** 2 <= 1.0
    h = np.where(inside, 0.03 + 0.06 * np.clip((x + a) / (2 * a), 0, 1), 0.0)
    spout = (x <= -a + 4 * s) & (x >= -a - 10 * s) & (np.abs(y - 6 * s) <= 3 * s)
    return np.where(spout & ~inside, 0.05, h)


SHAPES = {"mug": mug, "l_block": l_block, "kettle": kettle}


def render(shape, n, angle_rad, shift, s, rng_params):
    """Point-sampled crop [n, n]: the shape rotated by ``angle_rad`` CCW about the crop centre, then shifted
    by ``shift`` = (sx, sy) cells."""
    c = (n - 1) / 2.0
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    px, py = xx - c - shift[0], yy - c - shift[1]
    cs, sn = np.cos(angle_rad), np.sin(angle_rad)
    ox, oy = cs * px + sn * py, -sn * px + cs * py   # R(-angle) p
    return shape(ox, oy, s, np.random.default_rng(rng_params))


def corrupt(h, rng, s, holes=True):
    """Add 1.5 mm height noise; with ``holes``, also 1-3 occluded discs (unseen = 0) on the object and 5 %
    dropped cells anywhere."""
    n = h.shape[0]
    h = h + rng.normal(0.0, NOISE_M, h.shape)
    if holes:
        obj = np.argwhere(h > 0.02)
        yy, xx = np.mgrid[0:n, 0:n]
        for _ in range(int(rng.integers(1, 4))):
            cy, cx = obj[rng.integers(len(obj))]
            rad = rng.uniform(3, 7) * s
            h[(yy - cy) ** 2 + (xx - cx) ** 2 <= rad ** 2] = 0.0
        h[rng.random(h.shape) < 0.05] = 0.0
    return h.astype(np.float32)


def make_trial(rng, n, name):
    """(demo, live, yaw_deg, shift (sx, sy) cells) for one random trial of shape ``name`` at size n.

    The demo object itself sits at a random base yaw too, so that its straight edges are not all on the
    cell grid (a grid-aligned point-sampled edge hides its sub-cell position from any method)."""
    s = n / 128.0
    seed = int(rng.integers(1 << 31))
    base = float(rng.uniform(-180.0, 180.0))
    angle = float(rng.uniform(-180.0, 180.0))
    shift = rng.uniform(-6, 6, size=2) * s
    demo = render(SHAPES[name], n, np.deg2rad(base), (0.0, 0.0), s, seed)
    live = render(SHAPES[name], n, np.deg2rad(base + angle), shift, s, seed)
    return corrupt(demo, rng, s, holes=False), corrupt(live, rng, s), angle, shift


def angle_err(a, b):
    return np.abs((np.asarray(a, np.float64) - np.asarray(b, np.float64) + 180.0) % 360.0 - 180.0)


def _median_time(fn, reps):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), ts


def scipy_search(demo, live, angles_deg, method, sign):
    """The thesis' loop: rotate the live crop by each angle, correlate with the demo crop, argmax.
    Returns the live yaw (deg) of the best angle."""
    best, best_a = -np.inf, 0.0
    for a in angles_deg:
        rot = scipy.ndimage.rotate(live, a, reshape=False)
        if method == "direct":
            c = scipy.signal.correlate2d(demo, rot, mode="full")
        else:
            c = scipy.signal.correlate(demo, rot, mode="full", method="fft")
        v = c.max()
        if v > best:
            best, best_a = v, a
    return float(((-sign * best_a) + 180.0) % 360.0 - 180.0)


def ndimage_sign(n):
    """+1 if scipy.ndimage.rotate(img, a) turns an image by +a in our (x = column, y = row, CCW) convention."""
    s = n / 128.0
    demo = render(l_block, n, 0.0, (0, 0), s, 3)
    target = render(l_block, n, np.deg2rad(40.0), (0, 0), s, 3)
    plus = np.sum(scipy.ndimage.rotate(demo, 40.0, reshape=False) * target)
    minus = np.sum(scipy.ndimage.rotate(demo, -40.0, reshape=False) * target)
    return 1 if plus > minus else -1


def run_size(n, trials, rng, *, direct_angles, fft_reps, scipy_acc_trials, n_angles=360):
    names = list(SHAPES)
    angles_deg = -180.0 + np.arange(n_angles) * (360.0 / n_angles)
    est_fn = estimate_yaw_with_bank  # jitted inside (top-level jit with arj.align.XLA_CPU_OPTIONS)
    sign = ndimage_sign(n)
    errs, serrs, confs, arj_ts, bank_ts, per_shape = [], [], [], [], [], {k: [] for k in names}
    sample = None
    for t in range(trials):
        name = names[t % len(names)]
        demo, live, ang, shift = make_trial(rng, n, name)
        t0 = time.perf_counter()
        bank = jax.block_until_ready(make_demo_bank(demo, n_angles=n_angles))
        bank_ts.append(time.perf_counter() - t0)
        live_j = jnp.asarray(live)
        est = jax.block_until_ready(est_fn(bank, live_j))          # compiles on the first trial
        dt, _ = _median_time(lambda: jax.block_until_ready(est_fn(bank, live_j)), 3)
        arj_ts.append(dt)
        e = float(angle_err(est.angle_deg, ang))
        errs.append(e)
        per_shape[name].append(e)
        serrs.append(float(np.hypot(*(np.asarray(est.shift_px, np.float64) - shift))))
        confs.append(float(est.confidence))
        if sample is None:
            sample = (demo, live, ang)
    # baselines on the first trial's crops (timing), and a few trials for the FFT loop's accuracy
    demo, live, _ = sample
    a_direct = angles_deg[:: max(1, n_angles // max(1, direct_angles))][:direct_angles]
    t_direct, _ = _median_time(lambda: scipy_search(demo, live, a_direct, "direct", sign), 1)
    t_fft, _ = _median_time(lambda: scipy_search(demo, live, angles_deg, "fft", sign), fft_reps)
    acc_rng = np.random.default_rng(12345 + n)
    scipy_errs = []
    for t in range(scipy_acc_trials):
        d, l, ang, _ = make_trial(acc_rng, n, names[t % len(names)])
        scipy_errs.append(float(angle_err(scipy_search(d, l, angles_deg, "fft", sign), ang)))
    errs = np.asarray(errs)
    arj_ms = 1e3 * float(np.median(arj_ts))
    out = {
        "n": n, "angles": n_angles, "trials": trials,
        "arj_ms": round(arj_ms, 3),
        "arj_bank_ms": round(1e3 * float(np.median(bank_ts[1:] or bank_ts)), 1),
        "scipy_fft_ms": round(1e3 * t_fft, 1),
        "correlate2d_ms_per_angle": round(1e3 * t_direct / len(a_direct), 1),
        "correlate2d_angles_timed": len(a_direct),
        "speedup_vs_scipy_fft": round(1e3 * t_fft / arj_ms, 1),
        "speedup_vs_correlate2d": round(1e3 * t_direct / len(a_direct) * n_angles / arj_ms, 1),
        "angle_err_median_deg": round(float(np.median(errs)), 4),
        "angle_err_p90_deg": round(float(np.percentile(errs, 90)), 4),
        "angle_err_max_deg": round(float(errs.max()), 3),
        "fail_rate_5deg": round(float(np.mean(errs > 5.0)), 4),
        "shift_err_median_px": round(float(np.median(serrs)), 4),
        "shift_err_p90_px": round(float(np.percentile(serrs, 90)), 4),
        "confidence_median": round(float(np.median(confs)), 3),
        "angle_err_median_deg_by_shape": {k: round(float(np.median(v)), 4) for k, v in per_shape.items() if v},
        "scipy_fft_angle_err_median_deg": round(float(np.median(scipy_errs)), 4) if scipy_errs else None,
        "scipy_fft_fail_rate_5deg": round(float(np.mean(np.asarray(scipy_errs) > 5.0)), 4) if scipy_errs else None,
        "scipy_fft_accuracy_trials": scipy_acc_trials,
    }
    print(json.dumps(out), flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny run (a few trials, n = 64 and 128 only)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    if args.quick:
        plan = [(128, 6, dict(direct_angles=1, fft_reps=1, scipy_acc_trials=0)),
                (64, 6, dict(direct_angles=1, fft_reps=1, scipy_acc_trials=0))]
    else:
        plan = [(128, 150, dict(direct_angles=3, fft_reps=3, scipy_acc_trials=15)),
                (64, 90, dict(direct_angles=3, fft_reps=3, scipy_acc_trials=15)),
                (256, 45, dict(direct_angles=1, fft_reps=2, scipy_acc_trials=6))]
    t0 = time.perf_counter()
    load_before = os.getloadavg()[0]
    results = [run_size(n, trials, rng, **kw) for n, trials, kw in plan]
    top = dict(results[0])
    top["sizes"] = results[1:]
    top["quick"] = bool(args.quick)
    top["wall_s"] = round(time.perf_counter() - t0, 1)
    top["loadavg_1min_before_after"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    top["cpu_count"] = os.cpu_count()
    top["backend"] = jax.default_backend()
    print(json.dumps(top))


if __name__ == "__main__":
    main()
