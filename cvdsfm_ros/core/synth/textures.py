"""Procedural, analytically prefiltered texture primitives (numpy, float32).

Every primitive takes the texture-space filter width ``w`` (metres covered by one pixel at the
point) and returns the box-filtered value, so that distant surfaces fade to their mean instead
of aliasing: noise octaves shorter than two pixels are faded out (frequency clamping), stripes
and edges are integrated over the pixel footprint exactly.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

F32 = np.float32


def hash01(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """Return a deterministic pseudo-random value in [0, 1) per integer lattice point."""
    h = ix.astype(np.int64).astype(np.uint32) * np.uint32(0x8DA6B343)
    h ^= iy.astype(np.int64).astype(np.uint32) * np.uint32(0xD8163841)
    h ^= np.uint32((salt * 0x9E3779B1) & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(F32) * F32(1.0 / (1 << 24))


def value_noise(x: np.ndarray, y: np.ndarray, salt: int) -> np.ndarray:
    """Return smooth (quintic-interpolated) lattice value noise in [0, 1], period-free."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = (x - fx).astype(F32), (y - fy).astype(F32)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    sx = tx * tx * tx * (tx * (tx * 6 - 15) + 10)
    sy = ty * ty * ty * (ty * (ty * 6 - 15) + 10)
    a = hash01(ix, iy, salt)
    b = hash01(ix + 1, iy, salt)
    c = hash01(ix, iy + 1, salt)
    d = hash01(ix + 1, iy + 1, salt)
    ab = a + (b - a) * sx
    cd = c + (d - c) * sx
    return ab + (cd - ab) * sy


def octave_weight(w: np.ndarray, wavelength_m: float) -> np.ndarray:
    """Return 1 for octaves well above the Nyquist limit of filter width ``w``, fading to 0."""
    r = w / F32(wavelength_m)
    t = np.clip((F32(0.5) - r) / F32(0.25), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def fbm(x: np.ndarray, y: np.ndarray, w: np.ndarray, wavelength_m: float,
        min_wavelength_m: float, salt: int, gain: float = 0.55) -> np.ndarray:
    """Return prefiltered fractal noise centred on 0, roughly in [-0.5, 0.5].

    Octaves go from ``wavelength_m`` down to ``min_wavelength_m`` halving each time; each is
    faded out where the filter width is too wide for it, and octaves no pixel resolves are
    skipped entirely.
    """
    out = np.zeros(np.shape(x), F32)
    lam, amp, total, k = float(wavelength_m), 1.0, 0.0, 0
    w_min = float(np.min(w)) if np.size(w) else 0.0
    while lam >= min_wavelength_m:
        total += amp
        if w_min / lam < 0.5:
            wt = octave_weight(w, lam)
            n = value_noise(x / F32(lam), y / F32(lam), salt * 131 + k)
            out += F32(amp) * wt * (n - F32(0.5))
        lam *= 0.5
        amp *= gain
        k += 1
    return out / F32(max(total, 1e-9))


def box_coverage(d: np.ndarray, half_width_m: float, w: np.ndarray) -> np.ndarray:
    """Return the share of a pixel footprint [d - w/2, d + w/2] inside |d| < half_width."""
    hw = F32(half_width_m)
    lo = np.maximum(d - w / 2, -hw)
    hi = np.minimum(d + w / 2, hw)
    return np.clip((hi - lo) / np.maximum(w, F32(1e-6)), 0.0, 1.0)


def _pulse_integral(x: np.ndarray, period: float, duty: float) -> np.ndarray:
    """Return the integral from 0 to x of a pulse train that is 1 on [0, duty) of each period."""
    p = F32(period)
    k = np.floor(x / p)
    return k * F32(duty) + np.minimum(x - k * p, F32(duty))


def pulse_train(x: np.ndarray, period_m: float, duty_m: float, w: np.ndarray) -> np.ndarray:
    """Return the box-filtered pulse train (1 on [0, duty) modulo period) at x."""
    w = np.maximum(w, F32(1e-6))
    hi = _pulse_integral(x + w / 2, period_m, duty_m)
    lo = _pulse_integral(x - w / 2, period_m, duty_m)
    return np.clip((hi - lo) / w, 0.0, 1.0)


def cell_index(x: np.ndarray, period_m: float) -> np.ndarray:
    """Return the integer cell of a coordinate on a grid of the given period."""
    return np.floor(x / F32(period_m)).astype(np.int64)


def patches(x: np.ndarray, y: np.ndarray, w: np.ndarray, cell_m: float, density: float,
            salt: int) -> Tuple[np.ndarray, np.ndarray]:
    """Return (alpha, tint id in [0, 1)) of random discs / rectangles, at most one per cell.

    The edge is smoothed over the filter width and patches smaller than a pixel fade out.
    """
    cx, cy = cell_index(x, cell_m), cell_index(y, cell_m)
    present = hash01(cx, cy, salt) < density
    px = (cx + F32(0.25) + F32(0.5) * hash01(cx, cy, salt + 1)) * F32(cell_m)
    py = (cy + F32(0.25) + F32(0.5) * hash01(cx, cy, salt + 2)) * F32(cell_m)
    r = F32(cell_m) * (F32(0.12) + F32(0.3) * hash01(cx, cy, salt + 3))
    disc = hash01(cx, cy, salt + 4) < 0.5
    dx, dy = x - px, y - py
    dist = np.where(disc, np.sqrt(dx * dx + dy * dy), np.maximum(np.abs(dx), np.abs(dy) * 1.6))
    alpha = np.clip((r - dist) / np.maximum(w, F32(1e-6)) + F32(0.5), 0.0, 1.0)
    fade = np.clip(F32(1.5) - w / r, 0.0, 1.0)
    alpha = np.where(present, alpha * fade, F32(0.0))
    return alpha.astype(F32), hash01(cx, cy, salt + 5)
