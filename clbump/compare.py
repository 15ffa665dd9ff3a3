"""Comparing two grey images: SSIM, PSNR and absolute errors (data range 1)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["compare_images", "ssim_window"]

#: scikit-image's default SSIM window (7 x 7).
DEFAULT_WIN = 7


def ssim_window(shape) -> int:
    """The SSIM window side used for an image of this shape.

    scikit-image's default, 7, where both sides are at least 7 pixels;
    otherwise the largest odd size that fits the shorter side (5, 3 or 1).

    Parameters
    ----------
    shape : tuple of 2 ints

    Returns
    -------
    int
    """
    side = min(int(s) for s in shape)
    if side >= DEFAULT_WIN:
        return DEFAULT_WIN
    return side if side % 2 == 1 else side - 1


def compare_images(a, b) -> dict:
    """How different two images are.

    Parameters
    ----------
    a, b : (H, W) array_like
        Grey images of the same shape, values nominally in [0, 1] (the
        metrics use a data range of 1 whatever the values).

    Returns
    -------
    dict
        ``ssim`` : float
            :func:`skimage.metrics.structural_similarity` with
            ``data_range=1.0`` and scikit-image's default uniform 7 x 7 window.
            Images smaller than 7 pixels on a side use the largest odd
            window that fits (:func:`ssim_window`); a window of 1 (a side of
            1 or 2 pixels) uses the population covariance, as the sample
            covariance of one pixel is undefined, so SSIM there reduces to
            its per-pixel luminance term. 1 for identical images.
        ``psnr`` : float
            :func:`skimage.metrics.peak_signal_noise_ratio` with
            ``data_range=1``, in dB; ``inf`` for identical images.
        ``mean_abs``, ``max_abs`` : float
            Mean and largest ``|a - b|``; 0 for identical images.

    Raises
    ------
    ValueError
        The shapes differ (the message gives both), an image is not a
        non-empty 2-D array, or it holds NaN or Inf.
    """
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {a.shape} and {b.shape}")
    if a.ndim != 2 or a.size == 0:
        raise ValueError(f"images must be non-empty 2-D arrays, got shape {a.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("images must not hold NaN or Inf")

    win = ssim_window(a.shape)
    ssim = float(structural_similarity(a, b, data_range=1.0, win_size=win,
                                       use_sample_covariance=win > 1))
    diff = np.abs(a - b)
    if np.all(diff == 0):
        psnr = math.inf  # skimage gives inf too, but through a divide-by-zero warning
    else:
        psnr = float(peak_signal_noise_ratio(a, b, data_range=1))
    return {"ssim": ssim, "psnr": psnr, "mean_abs": float(diff.mean()), "max_abs": float(diff.max())}
