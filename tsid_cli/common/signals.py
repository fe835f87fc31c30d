"""Sampled signals: derivatives, smoothing, fractional time shifts, white-noise level.

All take uniformly sampled arrays (step dt in s) and work along one time axis, vectorised over
the others.
- `rate_derivative(x, dt, window_s, order, axis)`: smoothed time derivative (units of x per s),
  a Savitzky-Golay polynomial of `order` over about `window_s` seconds.
- `smooth(x, dt, window_s, order, axis)`: the same local polynomial's value (low-pass).
- `shift(y, lag, ends)`: y [..., N] delayed by lag (samples, fractional; one per row or one for
  all): y_out[k] = y(k - lag) by cubic (Catmull-Rom) interpolation.
- `noise_std(x, mask)`: white-noise standard deviation of channels x [S, N, nc] from their
  second differences, robust to manoeuvres.
"""

from __future__ import annotations

import math

import numpy as np

TRIM = 0.9
Z_TRIM = 1.6448536269514722          # the normal quantile of (1 + TRIM) / 2
TRIMMED_ABS_MEAN = 2.0 * (1.0 - math.exp(-0.5 * Z_TRIM**2)) / (math.sqrt(2.0 * math.pi) * TRIM)


def _window(n: int, dt: float, window_s: float, order: int) -> int:
    """Savitzky-Golay window (samples): about window_s, at least order + 2, at most n (odd)."""
    win = max(order + 2, int(round(window_s / dt)) | 1)
    return min(win, n if n % 2 else n - 1)


def rate_derivative(x: np.ndarray, dt: float, window_s: float, order: int, axis: int = 0) -> np.ndarray:
    """Time derivative of x along `axis` (units of x per s): Savitzky-Golay polynomial of `order`
    (lowered to the window's size on short records) over about window_s seconds, which
    differentiates without amplifying the noise as a plain difference does; a central difference
    when the record has fewer than 3 samples."""
    from scipy.signal import savgol_filter

    win = _window(x.shape[axis], dt, window_s, order)
    if win < 3:
        return np.gradient(x, dt, axis=axis)
    return savgol_filter(x, win, min(order, win - 1), deriv=1, delta=dt, axis=axis, mode="interp")


def smooth(x: np.ndarray, dt: float, window_s: float, order: int, axis: int = 0) -> np.ndarray:
    """x low-passed along `axis` by a Savitzky-Golay polynomial of `order` over about window_s
    seconds (at least order + 3 samples); unchanged when the record is not longer than that."""
    from scipy.signal import savgol_filter

    win = max(order + 3, int(round(window_s / dt)) | 1)
    if x.shape[axis] <= win:
        return x
    return savgol_filter(x, win, order, axis=axis, mode="interp")


def shift(y: np.ndarray, lag, ends: str = "hold") -> np.ndarray:
    """y [..., N] delayed by lag samples (fractional; a scalar, or one per row of y [...]):
    y_out[k] = y(k - lag) by cubic (Catmull-Rom) interpolation.

    Outside the record, ends = "hold" gives the first (last) sample; "repeat" evaluates the
    cubic through the end sample repeated, which eases from it over the first sample of lag (the
    recording convention of `tsid simulate`). Cubic rather than linear interpolation keeps a fit's
    cost smooth in the lag (linear interpolation smooths more between samples and makes local
    minima). Rows with one lag share one set of indices and weights (a batch has few distinct
    lags)."""
    n = y.shape[-1]
    lead = y.shape[:-1]
    lag = np.broadcast_to(np.asarray(lag, float), lead).reshape(-1)
    flat = y.reshape(-1, n)
    out = np.empty(flat.shape)
    values, which = np.unique(lag, return_inverse=True)
    which = which.reshape(-1)
    for j, value in enumerate(values):
        rows = np.flatnonzero(which == j)
        if ends == "hold":
            pos = np.clip(np.arange(n) - value, 0.0, n - 1.0)
            i1 = np.minimum(np.floor(pos).astype(int), n - 2)
        else:
            pos = np.arange(n) - value
            i1 = np.floor(pos).astype(int)
        f = pos - i1
        sub = flat[rows] if len(rows) < len(lag) else flat
        p0, p1, p2, p3 = (np.take(sub, np.clip(i1 + k, 0, n - 1), axis=-1) for k in (-1, 0, 1, 2))
        cubic = 2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3 + f * (3.0 * (p1 - p2) + p3 - p0)
        out[rows] = p1 + 0.5 * f * (p2 - p0 + f * cubic)
    return out.reshape(y.shape)


def noise_std(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """White-noise std [nc] of channels x [S, N, nc] over the samples where mask [S, N].

    From the second differences d (white noise of std s gives d of std s sqrt(6); a smooth
    signal contributes about x'' dt^2): the mean of |d| over its smallest 90 %, divided by that
    mean for a unit normal, so a manoeuvre's corners (the largest |d|) drop out. Unlike the
    median, the trimmed mean stays non-zero for a channel that rests on one quantisation level
    most of the time with noise below its LSB (a spoiler on its stop)."""
    d2 = x[:, 2:] - 2.0 * x[:, 1:-1] + x[:, :-2]
    ok = mask[:, 2:] & mask[:, 1:-1] & mask[:, :-2]
    d = np.sort(np.abs(d2[ok]), axis=0)
    keep = int(TRIM * len(d))
    if keep < 1:
        return np.zeros(x.shape[-1])
    return d[:keep].mean(axis=0) / (TRIMMED_ABS_MEAN * np.sqrt(6.0))
