"""Layer 3: metrics of predictive uncertainty (NumPy, float64; inputs are 1-D arrays of one length N).

``mean``, ``std`` (> 0), ``y`` in target units; ``std`` is the predictive standard deviation.

* ``error_std_fit(std, abs_err)``: the thesis' least-squares line |error| = slope * std + intercept with its
  coefficient of determination R^2 (computed in-distribution and out-of-distribution separately by
  ``summary``).
* ``rmse``; ``gaussian_nll`` (mean negative log density, nats); ``crps_gaussian`` (mean closed-form CRPS of
  N(mean, std^2), target units);
* ``calibration_curve`` (expected vs observed proportion of targets inside the central Gaussian intervals,
  expected proportions ``linspace(0, 1, num_bins)``) and ``miscalibration_area`` (the exact integral of
  |observed - expected| over the piecewise-linear curve; uncertainty-toolbox's definition);
* ``sharpness`` (root mean predicted variance, target units); ``interval_coverage`` (fraction of targets in
  mean +/- z std for a central ``level``);
* ``auroc(scores, labels)`` (probability a positive outranks a negative, ties counted half) and
  ``ood_auroc(std, is_ood)``: OOD detection from the predicted std.
* ``summary(mean, std, y, is_ood)``: all of the above for all / ID / OOD inputs, as a JSON-ready dict.
Bad input (wrong shapes, non-finite values, std <= 0) raises ``ValueError``.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import special, stats

__all__ = ["error_std_fit", "rmse", "gaussian_nll", "crps_gaussian", "calibration_curve", "miscalibration_area",
           "sharpness", "interval_coverage", "auroc", "ood_auroc", "scalar_metrics", "summary"]


def _vec(name, a, n=None, positive=False):
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name}: expected length {n}, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf ({int(np.sum(~np.isfinite(a)))} of {a.size} values)")
    if positive and not np.all(a > 0):
        raise ValueError(f"{name}: expected strictly positive values, min is {a.min()}")
    return a


def _triple(mean, std, y):
    mean = _vec("mean", mean)
    return mean, _vec("std", std, mean.size, positive=True), _vec("y", y, mean.size)


def error_std_fit(std, abs_err) -> dict:
    """Least-squares fit ``abs_err ~ slope * std + intercept``: dict(slope, intercept, r2, n). R^2 = 1 - SS_res
    / SS_tot; a constant ``abs_err`` gives 1.0 if fitted exactly else 0.0 (scikit-learn's convention); fewer
    than 2 points give NaNs."""
    s = _vec("std", std)
    e = _vec("abs_err", abs_err, s.size)
    n = s.size
    if n < 2:
        return {"slope": math.nan, "intercept": math.nan, "r2": math.nan, "n": n}
    sm, em = s.mean(), e.mean()
    sxx = np.sum((s - sm) ** 2)
    slope = float(np.sum((s - sm) * (e - em)) / sxx) if sxx > 0 else 0.0
    intercept = float(em - slope * sm)
    ss_res = float(np.sum((e - (slope * s + intercept)) ** 2))
    ss_tot = float(np.sum((e - em) ** 2))
    if ss_tot > 0:
        r2 = 1.0 - ss_res / ss_tot
    else:
        r2 = 1.0 if ss_res == 0 else 0.0
    return {"slope": slope, "intercept": intercept, "r2": float(r2), "n": n}


def rmse(mean, y) -> float:
    """Root mean squared error, target units."""
    m = _vec("mean", mean)
    return float(np.sqrt(np.mean((m - _vec("y", y, m.size)) ** 2)))


def gaussian_nll(mean, std, y) -> float:
    """Mean negative log density of ``y`` under N(mean, std^2), nats."""
    m, s, y = _triple(mean, std, y)
    return float(np.mean(0.5 * np.log(2 * np.pi * s ** 2) + 0.5 * ((y - m) / s) ** 2))


def crps_gaussian(mean, std, y) -> float:
    """Mean continuous ranked probability score of N(mean, std^2): std * (z (2 Phi(z) - 1) + 2 phi(z) -
    1/sqrt(pi)), z = (y - mean) / std."""
    m, s, y = _triple(mean, std, y)
    z = (y - m) / s
    phi = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
    Phi = 0.5 * (1 + special.erf(z / np.sqrt(2)))
    return float(np.mean(s * (z * (2 * Phi - 1) + 2 * phi - 1 / np.sqrt(np.pi))))


def calibration_curve(mean, std, y, num_bins: int = 100):
    """``(expected, observed)`` float64 [num_bins]: for each expected proportion p in linspace(0, 1,
    num_bins), the observed fraction of targets with |y - mean| / std <= Phi^-1(0.5 + p / 2)."""
    m, s, y = _triple(mean, std, y)
    if int(num_bins) < 2:
        raise ValueError(f"num_bins: expected >= 2, got {num_bins}")
    expected = np.linspace(0.0, 1.0, int(num_bins))
    bound = stats.norm.ppf(0.5 + expected / 2.0)
    z = np.abs(y - m) / s
    observed = (z[:, None] <= bound[None, :]).mean(0)
    return expected, observed


def miscalibration_area(mean, std, y, num_bins: int = 100) -> float:
    """Area between the calibration curve and the diagonal (0 = calibrated, max 0.5)."""
    x, o = calibration_curve(mean, std, y, num_bins)
    d = o - x
    dl, dr, h = d[:-1], d[1:], np.diff(x)
    same = dl * dr >= 0
    area_same = h * np.abs(dl + dr) / 2
    denom = np.where(same, 1.0, np.abs(dl) + np.abs(dr))
    area_cross = h * (dl ** 2 + dr ** 2) / (2 * denom)
    return float(np.sum(np.where(same, area_same, area_cross)))


def sharpness(std) -> float:
    """sqrt(mean(std^2)), target units."""
    s = _vec("std", std, positive=True)
    return float(np.sqrt(np.mean(s ** 2)))


def interval_coverage(mean, std, y, level: float = 0.95) -> float:
    """Fraction of targets inside the central ``level`` Gaussian interval mean +/- Phi^-1((1+level)/2) std."""
    if not 0 < level < 1:
        raise ValueError(f"level: expected a probability in (0, 1), got {level}")
    m, s, y = _triple(mean, std, y)
    z = stats.norm.ppf(0.5 + level / 2)
    return float(np.mean(np.abs(y - m) <= z * s))


def auroc(scores, labels) -> float:
    """Area under the ROC curve of ``scores`` for boolean ``labels`` (Mann-Whitney U / (n_pos n_neg), ties
    counted half). NaN if one class is empty."""
    sc = _vec("scores", scores)
    lab = np.asarray(labels)
    if lab.shape != sc.shape:
        raise ValueError(f"labels: expected shape {sc.shape}, got {lab.shape}")
    lab = lab.astype(bool)
    n_pos, n_neg = int(lab.sum()), int((~lab).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = stats.rankdata(sc)  # average ranks for ties
    u = ranks[lab].sum() - n_pos * (n_pos + 1) / 2
    return float(u / (n_pos * n_neg))


def ood_auroc(std, is_ood) -> float:
    """AUROC of detecting out-of-distribution inputs by their predicted std."""
    return auroc(std, is_ood)


def scalar_metrics(mean, std, y, num_bins: int = 100) -> dict:
    """rmse, nll, crps, miscal_area, sharpness, coverage_68 / coverage_95, mean_std for one set of points."""
    m, s, y = _triple(mean, std, y)
    if m.size == 0:
        return {}
    return {"rmse": rmse(m, y), "nll": gaussian_nll(m, s, y), "crps": crps_gaussian(m, s, y),
            "miscal_area": miscalibration_area(m, s, y, num_bins), "sharpness": sharpness(s),
            "coverage_68": interval_coverage(m, s, y, 0.6826894921370859),
            "coverage_95": interval_coverage(m, s, y, 0.95), "mean_std": float(s.mean())}


def summary(mean, std, y, is_ood, num_bins: int = 100) -> dict:
    """All metrics for one method on one test set: ``{"all", "id", "ood"}: scalar_metrics``,
    ``fit_id`` / ``fit_ood``: ``error_std_fit`` of |y - mean| on std, ``ood_auroc``, ``std_ratio_ood_id``
    (mean OOD std / mean ID std) and ``finite`` (False, with every metric NaN, if any prediction is NaN/inf
    -- a diverged run is reported, not hidden)."""
    mean = np.asarray(mean, np.float64).reshape(-1)
    std = np.asarray(std, np.float64).reshape(-1)
    y = _vec("y", np.asarray(y, np.float64).reshape(-1), mean.size)
    ood = np.asarray(is_ood, bool).reshape(-1)
    if ood.shape != mean.shape:
        raise ValueError(f"is_ood: expected {mean.shape[0]} flags, got shape {ood.shape}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
        nanblock = {k: math.nan for k in ("rmse", "nll", "crps", "miscal_area", "sharpness", "coverage_68",
                                          "coverage_95", "mean_std")}
        nanfit = {"slope": math.nan, "intercept": math.nan, "r2": math.nan, "n": 0}
        return {"finite": False, "all": nanblock, "id": dict(nanblock), "ood": dict(nanblock),
                "fit_id": nanfit, "fit_ood": dict(nanfit), "ood_auroc": math.nan, "std_ratio_ood_id": math.nan}
    err = np.abs(y - mean)
    out = {"finite": True, "all": scalar_metrics(mean, std, y, num_bins)}
    for name, sel in (("id", ~ood), ("ood", ood)):
        out[name] = scalar_metrics(mean[sel], std[sel], y[sel], num_bins) if sel.any() else {}
        out["fit_" + name] = error_std_fit(std[sel], err[sel])
    out["ood_auroc"] = ood_auroc(std, ood)
    out["std_ratio_ood_id"] = (float(std[ood].mean() / std[~ood].mean()) if ood.any() and (~ood).any()
                               else math.nan)
    return out
