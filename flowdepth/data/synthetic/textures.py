"""Procedural, seeded, anti-aliased textures.

Every texture is a function of a surface point in its object's own coordinates, so a
surface looks exactly the same in every frame (brightness constancy holds by construction).
Detail finer than the pixel footprint would alias and break that constancy between frames,
so each noise octave fades out, and each stripe/edge is box-filtered, once it gets close to
the footprint (the size of one pixel on the surface, in metres).
"""

from __future__ import annotations

import numpy as np

_M1, _M2, _M3 = (
    np.uint64(0x9E3779B97F4A7C15),
    np.uint64(0xBF58476D1CE4E5B9),
    np.uint64(0x94D049BB133111EB),
)


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Uniform [0, 1) value per integer lattice point (splitmix64 finaliser)."""
    h = ix.astype(np.int64).view(np.uint64) * _M1
    h ^= iy.astype(np.int64).view(np.uint64) * _M2
    h ^= np.asarray(seed, np.int64).view(np.uint64) * _M3
    h ^= h >> np.uint64(31)
    h *= _M2
    h ^= h >> np.uint64(29)
    h *= _M3
    h ^= h >> np.uint64(32)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def value_noise(x: np.ndarray, y: np.ndarray, seed) -> np.ndarray:
    """Smooth 2-D value noise in [0, 1] with unit lattice spacing."""
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    fx = fx * fx * fx * (fx * (fx * 6 - 15) + 10)  # quintic fade: C2-continuous
    fy = fy * fy * fy * (fy * (fy * 6 - 15) + 10)
    ix, iy = x0.astype(np.int64), y0.astype(np.int64)
    seed = np.broadcast_to(np.asarray(seed, np.int64), ix.shape)
    v00, v10 = _hash01(ix, iy, seed), _hash01(ix + 1, iy, seed)
    v01, v11 = _hash01(ix, iy + 1, seed), _hash01(ix + 1, iy + 1, seed)
    top = v00 + (v10 - v00) * fx
    bottom = v01 + (v11 - v01) * fx
    return top + (bottom - top) * fy


def octave_weight(wavelength, footprint: np.ndarray) -> np.ndarray:
    """1 for detail >= 4 pixels across, fading to 0 at 2 pixels."""
    return np.clip(wavelength / (2.0 * footprint) - 1.0, 0.0, 1.0)


def fractal_noise(x, y, seed, footprint, base_wavelength: float, octaves: int, gain: float = 0.55):
    """Zero-mean multi-octave noise (roughly in [-0.6, 0.6]) with footprint-faded octaves."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    footprint = np.broadcast_to(np.asarray(footprint, np.float64), x.shape)
    total = np.zeros(x.shape)
    amplitude = 1.0
    seed = np.asarray(seed, np.int64)
    for octave in range(octaves):
        wavelength = base_wavelength / 2.0**octave
        weight = amplitude * octave_weight(wavelength, footprint)
        active = np.flatnonzero(weight > 0)
        if len(active) == len(total):
            noise = value_noise(x / wavelength, y / wavelength, seed + 7919 * octave)
            total += weight * (noise - 0.5)
        elif len(active):  # fine octaves only matter on the nearest surfaces
            s = seed if seed.ndim == 0 else seed[active]
            noise = value_noise(x[active] / wavelength, y[active] / wavelength, s + 7919 * octave)
            total[active] += weight[active] * (noise - 0.5)
        amplitude *= gain
    return total


def band_coverage(x, lo, hi, footprint):
    """Fraction of the pixel footprint [x - w/2, x + w/2] that lies inside [lo, hi]."""
    w = np.maximum(footprint, 1e-9)
    return np.clip((np.minimum(x + w / 2, hi) - np.maximum(x - w / 2, lo)) / w, 0.0, 1.0)


def periodic_coverage(x, period, lo, hi, footprint):
    """Box-filtered coverage of the repeating interval [lo, hi] + k * period (0 <= lo < hi <= period).

    Once the footprint approaches the period the pattern fades to its mean (the duty cycle).
    """
    xm = np.mod(x, period)
    coverage = sum(band_coverage(xm + shift, lo, hi, footprint) for shift in (-period, 0.0, period))
    coverage = np.minimum(coverage, 1.0)
    fade = np.clip(footprint / period * 4.0 - 1.0, 0.0, 1.0)
    return (1 - fade) * coverage + fade * (hi - lo) / period


def mix(a, b, t):
    """Linear blend of colours a, b (..., 3) by t (...)."""
    t = np.asarray(t)[..., None]
    return a * (1 - t) + b * t
