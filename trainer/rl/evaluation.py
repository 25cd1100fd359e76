"""How well a reward model ranks behaviour, where the env's own reward is the goal."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from trainer.rl.segments import SegmentData, stack_segments


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (ties get their average rank); NaN for < 2 points or no spread."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"need two (N,) arrays, got {x.shape} and {y.shape}")
    if x.size < 2:
        return float("nan")
    rx, ry = _average_ranks(x), _average_ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denominator = math.sqrt(float((rx**2).sum() * (ry**2).sum()))
    return float((rx * ry).sum() / denominator) if denominator > 0 else float("nan")


def _average_ranks(a: np.ndarray) -> np.ndarray:
    order = np.argsort(a, kind="stable")
    ranks = np.empty(a.size)
    ranks[order] = np.arange(a.size, dtype=np.float64)
    _, inverse, counts = np.unique(a, return_inverse=True, return_counts=True)
    return (np.bincount(inverse, weights=ranks) / counts)[inverse]


def held_out_spearman(ensemble: Any, segments: Sequence[SegmentData]) -> float:
    """Spearman of the ensemble's mean predicted return vs the true return over `segments`.

    Given segments nobody labelled (the candidate pool), it says how well the reward model
    ranks behaviour it was not trained on; NaN for fewer than two segments.
    """
    if len(segments) < 2:
        return float("nan")
    observations, actions = stack_segments(list(segments))
    return return_spearman(ensemble, observations, actions, np.array([s.true_return for s in segments]))


def return_spearman(ensemble: Any, observations: np.ndarray, actions: np.ndarray, true_returns: np.ndarray) -> float:
    """`held_out_spearman` on segments given as arrays: (N, k, obs_dim), (N, k, act_dim), (N,) true
    returns (an exported dataset's, research.offline_fit); NaN for fewer than two segments."""
    if len(true_returns) < 2:
        return float("nan")
    predicted = ensemble.member_segment_returns(observations, actions).mean(axis=0)
    return spearman(predicted, np.asarray(true_returns, dtype=np.float64))
