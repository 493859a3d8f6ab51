"""The paper's analyses and reporting protocols: Fréchet distance, Pearson correlation, paper and final returns."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

logger = logging.getLogger(__name__)

SMOOTH_WINDOW = 4  # the reference's plot script: edge-padded 4-point moving average of each seed's curve
FINAL_EVALS = 5  # final-return protocol: mean of the last 5 evaluations

ArrayLike = np.ndarray | Tensor | Sequence[float]


def _array(x: ArrayLike) -> np.ndarray:
    return (x.detach().double().cpu().numpy() if isinstance(x, Tensor) else np.asarray(x, dtype=np.float64))


def psd_sqrt(m: np.ndarray) -> np.ndarray:
    """Square root of a symmetric positive semi-definite matrix (eigh; round-off negatives clamped to 0)."""
    values, vectors = np.linalg.eigh((m + m.T) / 2)
    return (vectors * np.sqrt(np.clip(values, 0.0, None))) @ vectors.T


def gaussian_stats(x: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Mean and (unbiased) covariance of samples `x` of shape (n, d), n >= 2."""
    x = _array(x)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"need samples of shape (n >= 2, d), got {x.shape}")
    return x.mean(axis=0), np.atleast_2d(np.cov(x, rowvar=False))


def frechet_distance_gaussians(mu1: np.ndarray, cov1: np.ndarray, mu2: np.ndarray, cov2: np.ndarray) -> float:
    """||mu1 - mu2||^2 + tr(S1 + S2 - 2 (S1^1/2 S2 S1^1/2)^1/2) between N(mu1, S1) and N(mu2, S2)."""
    if mu1.shape != mu2.shape or cov1.shape != cov2.shape:
        raise ValueError(f"dims differ: {mu1.shape} vs {mu2.shape}")
    root1 = psd_sqrt(cov1)
    cross = np.sqrt(np.clip(np.linalg.eigvalsh(root1 @ cov2 @ root1), 0.0, None)).sum()
    return float(((mu1 - mu2) ** 2).sum() + np.trace(cov1) + np.trace(cov2) - 2.0 * cross)


def frechet_distance(x: ArrayLike, y: ArrayLike) -> float:
    """Fréchet distance between Gaussians fitted to two sample sets of shape (n, d) and (m, d)."""
    return frechet_distance_gaussians(*gaussian_stats(x), *gaussian_stats(y))


def nearest_neighbour_ratio(samples: Tensor, reference: Tensor) -> float:
    """Median distance of each sample to its nearest reference row, over the median distance of each reference row
    to its nearest other reference row: ~0 for near-copies of the reference, ~1 for samples spread like it."""
    own = torch.cdist(reference, reference).fill_diagonal_(float("inf")).min(dim=1).values.median()
    return float(torch.cdist(samples, reference).min(dim=1).values.median() / own)


def pearson(x: ArrayLike, y: ArrayLike) -> float:
    """Pearson correlation of two equal-length vectors (nan if either is constant)."""
    x, y = _array(x).ravel(), _array(y).ravel()
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"need two vectors of the same length >= 2, got {x.shape} and {y.shape}")
    dx, dy = x - x.mean(), y - y.mean()
    denom = np.sqrt((dx * dx).sum() * (dy * dy).sum())
    return float((dx * dy).sum() / denom) if denom > 0 else float("nan")


def smooth(curve: ArrayLike, window: int = SMOOTH_WINDOW) -> np.ndarray:
    """Moving average with edge padding (window // 2 - 1 before, window // 2 after): same length as `curve`."""
    c = _array(curve)
    padded = np.pad(c, (window // 2 - 1, window // 2), mode="edge")
    return np.convolve(padded, np.ones(window) / window, mode="valid")


def _curves(curves: ArrayLike) -> np.ndarray:
    c = _array(curves)
    if c.ndim != 2 or c.size == 0:
        raise ValueError(f"need returns of shape (seeds, evaluations), got {c.shape}")
    return c


def paper_protocol(curves: ArrayLike) -> tuple[float, float]:
    """(max over evaluations of the seed mean of 4-point-smoothed curves, seed std there) for (seeds, evals).

    Stds here are over seeds with ddof 0, as the reference's np.std."""
    smoothed = np.stack([smooth(c) for c in _curves(curves)])
    mean = smoothed.mean(axis=0)
    best = int(np.argmax(mean))
    return float(mean[best]), float(smoothed[:, best].std())


def final_protocol(curves: ArrayLike, last: int = FINAL_EVALS) -> tuple[float, float]:
    """(seed mean, seed std) of each seed's mean over its last `last` evaluations (all, if fewer)."""
    per_seed = _curves(curves)[:, -last:].mean(axis=1)
    return float(per_seed.mean()), float(per_seed.std())


def fraction(value: float, expert_return: float) -> float:
    """`value` as a fraction of the expert return (nan for an expert return of 0)."""
    return value / expert_return if expert_return else float("nan")


def measured(metric: Callable[[], float]) -> float | None:
    """`metric()`, or None (left out of the log line) when the run's samples cannot give it."""
    try:
        value = metric()
    except (ValueError, np.linalg.LinAlgError) as e:
        logger.debug("sd2ail: analysis metric not computed: %s", e)
        return None
    return value if np.isfinite(value) else None
