"""Query selection: which candidate segments (or pairs) to ask a person about.

Uniform sampling, or ensemble disagreement over a larger candidate pool followed by
picking its top, optionally in turn from each class the candidates are predicted in
(docs/method.md, "Query selection").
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


def preference_entropy(member_returns_a: np.ndarray, member_returns_b: np.ndarray) -> np.ndarray:
    """Entropy of the ensemble-mean P(a ≻ b): highest where the model can't tell the pair apart.

    Args:
        member_returns_a, member_returns_b: (M, N) predicted returns of each pair's segments.
    Returns:
        (N,) entropy in nats, in [0, log 2].
    """
    a = np.asarray(member_returns_a, dtype=np.float64)
    b = np.asarray(member_returns_b, dtype=np.float64)
    p = (1.0 / (1.0 + np.exp(-(a - b)))).mean(axis=0)
    return _entropy(np.stack([p, 1.0 - p], axis=-1))


def rating_entropy(
    member_returns: np.ndarray,
    labelled_member_returns: np.ndarray,
    ratings: np.ndarray,
    n_classes: int,
    k: float = 30.0,
) -> np.ndarray:
    """Entropy of the ensemble-mean class distribution Q over candidates (`class_probabilities`).

    Returns:
        (N,) entropy in nats, in [0, log n].
    """
    return _entropy(class_probabilities(member_returns, labelled_member_returns, ratings, n_classes, k))


def select_class_balanced(scores: np.ndarray, classes: np.ndarray, n: int) -> np.ndarray:
    """n candidates taken in turn from each predicted class, each class's highest score first.

    Against rounds that ask about one class only (ERL-VLM's stratified selection): every class
    the candidates are predicted in gives one before any gives two. In each turn the classes go
    in the order of the best score they have left.

    Args:
        scores: (N,) e.g. disagreement per candidate.
        classes: (N,) each candidate's predicted class.
        n: how many to pick; at most N are returned.
    Returns:
        (min(n, N),) int64 distinct indices into ``scores``.
    """
    if n < 0:
        raise ValueError(f"n must be non-negative, got {n}")
    scores = np.asarray(scores, dtype=np.float64)
    classes = np.asarray(classes)
    if scores.shape != classes.shape or scores.ndim != 1:
        raise ValueError(f"scores and classes must both be (N,), got {scores.shape} and {classes.shape}")
    per_class = [list(select_top(np.where(classes == c, scores, -np.inf), int((classes == c).sum())))
                 for c in np.unique(classes)]
    chosen: list[int] = []
    while len(chosen) < min(n, scores.size):
        turn = sorted((queue for queue in per_class if queue), key=lambda q: (-scores[q[0]], q[0]))
        chosen += [queue.pop(0) for queue in turn][: min(n, scores.size) - len(chosen)]
    return np.asarray(chosen, dtype=np.int64)


def class_probabilities(
    member_returns: np.ndarray,
    labelled_member_returns: np.ndarray,
    ratings: np.ndarray,
    n_classes: int,
    k: float = 30.0,
) -> np.ndarray:
    """The ensemble-mean class distribution Q of each candidate.

    Each member normalises the candidates' returns together with the labelled segments' and
    places the class boundaries from the labels, as the rating loss does.

    Args:
        member_returns: (M, N) predicted returns of the candidates.
        labelled_member_returns: (M, L) predicted returns of the labelled segments (L ≥ 1).
        ratings: (L,) their classes.
        n_classes: number of rating classes n.
        k: sharpness of Q.
    Returns:
        (N, n) probabilities; rows sum to 1.
    """
    import torch

    from trainer.rl.losses import normalize_returns, rating_boundaries, rating_probabilities

    candidates = torch.as_tensor(np.asarray(member_returns, dtype=np.float64))
    labelled = torch.as_tensor(np.asarray(labelled_member_returns, dtype=np.float64))
    ratings_t = torch.as_tensor(np.asarray(ratings, dtype=np.int64))
    n = candidates.shape[1]
    q = torch.zeros(n, n_classes, dtype=torch.float64)
    for m in range(candidates.shape[0]):
        normalized = normalize_returns(torch.cat([labelled[m], candidates[m]]))
        boundaries = rating_boundaries(normalized[: labelled.shape[1]], ratings_t, n_classes)
        q += rating_probabilities(normalized[labelled.shape[1] :], boundaries, k)
    return (q / candidates.shape[0]).numpy()


def _entropy(p: np.ndarray) -> np.ndarray:
    """(..., C) probabilities -> (...) entropy in nats."""
    p = np.clip(p, 1e-12, 1.0)
    return -(p * np.log(p)).sum(axis=-1)
