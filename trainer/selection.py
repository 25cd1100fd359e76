"""Query selection: which candidate segments (or pairs) to ask a person about.

Uniform sampling, or ensemble disagreement over a larger candidate pool followed by
picking its top (design.md §1).
"""

from __future__ import annotations

import numpy as np


def rating_disagreement(member_returns: np.ndarray) -> np.ndarray:
    """Std over ensemble members of the predicted segment return R̂(σ).

    Args:
        member_returns: (M, N) predicted returns, one row per member.
    Returns:
        (N,) disagreement; 0 where all members agree.
    """
    member_returns = np.asarray(member_returns, dtype=np.float64)
    if member_returns.ndim != 2:
        raise ValueError(f"member_returns must be (M, N), got shape {member_returns.shape}")
    return member_returns.std(axis=0)


def preference_disagreement(member_returns_a: np.ndarray, member_returns_b: np.ndarray) -> np.ndarray:
    """Std over ensemble members of the Bradley–Terry probability P(a ≻ b).

    Args:
        member_returns_a, member_returns_b: (M, N) predicted returns of each pair's
            segments a and b, one row per member.
    Returns:
        (N,) disagreement; 0 where all members agree.
    """
    a = np.asarray(member_returns_a, dtype=np.float64)
    b = np.asarray(member_returns_b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"returns must both be (M, N), got {a.shape} and {b.shape}")
    # sigmoid via tanh: no overflow for large return gaps.
    prob_a = 0.5 * (1.0 + np.tanh((a - b) / 2.0))
    return prob_a.std(axis=0)


def select_top(scores: np.ndarray, n: int) -> np.ndarray:
    """Indices of the n highest scores, highest first (ties: lower index first).

    Args:
        scores: (N,) e.g. disagreement per candidate.
        n: how many to pick; at most N are returned.
    Returns:
        (min(n, N),) int64 indices into ``scores``.
    """
    if n < 0:
        raise ValueError(f"n must be non-negative, got {n}")
    scores = np.asarray(scores, dtype=np.float64)
    # Stable sort on the negated scores keeps equal scores in index order; NaNs go last.
    order = np.argsort(-scores, kind="stable")
    return order[:n].astype(np.int64)


def select_uniform(n_candidates: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """n distinct candidate indices drawn uniformly at random.

    Args:
        n_candidates: size N of the candidate pool.
        n: how many to pick; at most N are returned.
        rng: source of randomness.
    Returns:
        (min(n, N),) int64 distinct indices in [0, N).
    """
    if n < 0 or n_candidates < 0:
        raise ValueError(f"n and n_candidates must be non-negative, got {n}, {n_candidates}")
    return rng.choice(n_candidates, size=min(n, n_candidates), replace=False).astype(np.int64)
