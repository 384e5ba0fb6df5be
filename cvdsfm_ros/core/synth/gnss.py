"""Simulated GNSS fixes and compass headings with configurable noise.

Horizontal errors are Gaussian per axis (optionally first-order Gauss-Markov correlated in
time, same stationary sigma) plus occasional multipath outliers of a uniform magnitude in a
random direction; the reported sigma stays nominal, as a receiver would report it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class NoiseModel:
    """Noise of one vehicle's GNSS receiver and compass."""

    sigma_h_m: float
    sigma_v_m: float
    outlier_rate: float
    outlier_range_m: tuple
    heading_sigma_rad: float
    correlation_s: float = 0.0


@dataclass
class Fixes:
    """Noisy positions (N, 3) ENU, headings (N,) and which fixes are outliers."""

    enu_m: np.ndarray
    heading_rad: np.ndarray
    outlier: np.ndarray


def _correlated(rng: np.random.Generator, stamps_s: np.ndarray, sigma: float, tau_s: float,
                dims: int) -> np.ndarray:
    """Zero-mean noise (N, dims) with std sigma, white or Gauss-Markov with time constant."""
    n = len(stamps_s)
    white = rng.normal(0.0, 1.0, (n, dims))
    if tau_s <= 0 or n == 0:
        return sigma * white
    out = np.empty_like(white)
    out[0] = white[0]
    for k in range(1, n):
        a = math.exp(-max(stamps_s[k] - stamps_s[k - 1], 0.0) / tau_s)
        out[k] = a * out[k - 1] + math.sqrt(1 - a * a) * white[k]
    return sigma * out


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)


def simulate(rng: np.random.Generator, true_enu_m: np.ndarray, true_yaw_rad: np.ndarray,
             stamps_ns: np.ndarray, model: NoiseModel) -> Fixes:
    """Draw noisy fixes and headings for one vehicle's frames (in time order)."""
    true_enu_m = np.asarray(true_enu_m, float).reshape(-1, 3)
    n = len(true_enu_m)
    t = np.asarray(stamps_ns, float) * 1e-9
    err = np.zeros((n, 3))
    err[:, :2] = _correlated(rng, t, model.sigma_h_m, model.correlation_s, 2)
    err[:, 2] = _correlated(rng, t, model.sigma_v_m, model.correlation_s, 1)[:, 0]
    outlier = rng.uniform(size=n) < model.outlier_rate
    k = int(outlier.sum())
    if k:
        mag = rng.uniform(*model.outlier_range_m, k)
        ang = rng.uniform(0, 2 * np.pi, k)
        err[outlier, 0] += mag * np.cos(ang)
        err[outlier, 1] += mag * np.sin(ang)
    heading = wrap_angle(np.asarray(true_yaw_rad, float)
                         + rng.normal(0.0, model.heading_sigma_rad, n))
    return Fixes(true_enu_m + err, heading, outlier)
