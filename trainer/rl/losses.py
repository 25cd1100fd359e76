"""Losses of rating-based RL (RbRL, White et al. 2024) and the preference baseline.

Notation follows the paper and docs/method.md: R̂ is a predicted segment return, R̃ its
value normalised over the batch, R̄_0..R̄_n the rating class boundaries and Q_σ(i) the
modelled probability that segment σ has rating class i.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

# Floor of the normalising range, so constant returns give R̃ = 0 instead of 0/0.
NORMALIZE_EPS = 1e-8


def normalize_returns(returns: Tensor) -> Tensor:
    """Min–max normalise predicted returns over the batch.

    R̃ = (R̂ − min R̂) / max(max R̂ − min R̂, 1e-8). The gradient flows through min and
    max as well (ties share it evenly).

    Args:
        returns: (B,) predicted segment returns R̂.
    Returns:
        (B,) normalised returns R̃ in [0, 1].
    """
    low = returns.amin()
    high = returns.amax()
    return (returns - low) / torch.clamp(high - low, min=NORMALIZE_EPS)


def rating_boundaries(normalized: Tensor, ratings: Tensor, n_classes: int) -> Tensor:
    """Class boundaries 0 = R̄_0 ≤ R̄_1 ≤ … ≤ R̄_n = 1 fitted to the batch's labels.

    Sort R̃ ascending as s_1 ≤ … ≤ s_l and let c_i be the number of labels with class
    < i. For i = 1..n−1: R̄_i = 0 if c_i = 0, 1 if c_i = l, else (s_{c_i} + s_{c_i+1}) / 2.
    An empty class so gets a zero-width interval. The result is detached: the paper
    treats the boundaries as constants of the loss.

    Args:
        normalized: (B,) normalised returns R̃.
        ratings: (B,) integer classes in [0, n_classes).
        n_classes: number of rating classes n (≥ 2).
    Returns:
        (n_classes + 1,) non-decreasing boundaries, same dtype as ``normalized``.
    """
    _check_ratings(ratings, n_classes)
    normalized = normalized.detach()
    n_labels = normalized.shape[0]
    sorted_returns, _ = torch.sort(normalized)
    counts = torch.bincount(ratings.long(), minlength=n_classes)
    # c_i for i = 1..n-1: labels strictly below class i.
    below = torch.cumsum(counts, dim=0)[:-1]
    # s_{c_i} and s_{c_i+1} (1-based) are sorted[c_i - 1] and sorted[c_i]; the clamps
    # only matter where c_i is 0 or l, which the where() below overrides.
    lower = sorted_returns[torch.clamp(below - 1, 0, n_labels - 1)]
    upper = sorted_returns[torch.clamp(below, 0, n_labels - 1)]
    inner = (lower + upper) / 2
    inner = torch.where(below == 0, torch.zeros_like(inner), inner)
    inner = torch.where(below == n_labels, torch.ones_like(inner), inner)
    zero = normalized.new_zeros(1)
    one = normalized.new_ones(1)
    return torch.cat([zero, inner, one])


def rating_logits(normalized: Tensor, boundaries: Tensor, k: float = 30.0) -> Tensor:
    """Unnormalised log Q: −k (R̃ − R̄_i)(R̃ − R̄_{i+1}) for each class i.

    Args:
        normalized: (B,) normalised returns R̃.
        boundaries: (n + 1,) class boundaries R̄_0..R̄_n.
        k: sharpness; larger k concentrates Q on the class whose interval holds R̃.
    Returns:
        (B, n) logits; positive only for the class whose interval contains R̃.
    """
    x = normalized.unsqueeze(-1)
    return -k * (x - boundaries[:-1]) * (x - boundaries[1:])


def rating_probabilities(normalized: Tensor, boundaries: Tensor, k: float = 30.0) -> Tensor:
    """Class probabilities Q_σ(i) = softmax_i(−k (R̃ − R̄_i)(R̃ − R̄_{i+1})).

    Args:
        normalized: (B,) normalised returns R̃.
        boundaries: (n + 1,) class boundaries R̄_0..R̄_n.
        k: sharpness.
    Returns:
        (B, n) probabilities; rows sum to 1.
    """
    return torch.softmax(rating_logits(normalized, boundaries, k), dim=-1)


def rating_loss(
    returns: Tensor, ratings: Tensor, n_classes: int, k: float = 30.0, weights: Tensor | None = None
) -> Tensor:
    """RbRL loss: mean over the batch of −log Q_σ(c_σ) (weighted mean if `weights` given).

    Normalisation and boundaries use this batch only; the gradient flows through the
    normalisation but not the (detached) boundaries. Finite for a batch of one,
    constant returns, ties and empty classes (log_softmax, no log of a probability).

    Args:
        returns: (B,) predicted segment returns R̂.
        ratings: (B,) integer classes in [0, n_classes).
        n_classes: number of rating classes n.
        k: sharpness of Q.
        weights: optional (B,) per-label weights, e.g. inverse class frequencies.
    Returns:
        scalar loss.
    """
    normalized = normalize_returns(returns)
    boundaries = rating_boundaries(normalized, ratings, n_classes)
    logits = rating_logits(normalized, boundaries, k)
    if weights is None:
        return F.cross_entropy(logits, ratings.long())
    per_label = F.cross_entropy(logits, ratings.long(), reduction="none")
    return (per_label * weights).sum() / weights.sum()


def preference_probabilities(returns_a: Tensor, returns_b: Tensor) -> Tensor:
    """Bradley–Terry probability that segment a is better: softmax(R̂_a, R̂_b)[a].

    Args:
        returns_a, returns_b: (B,) predicted returns of the two segments of each pair.
    Returns:
        (B,) P(a ≻ b).
    """
    return torch.sigmoid(returns_a - returns_b)


def preference_loss(returns_a: Tensor, returns_b: Tensor, preferences: Tensor) -> Tensor:
    """PbRL loss (Christiano et al. 2017): mean cross-entropy against soft labels.

    Args:
        returns_a, returns_b: (B,) predicted returns of the two segments of each pair.
        preferences: (B,) 0 = a better, 1 = b better, 0.5 = equally good.
    Returns:
        scalar loss.
    """
    logits = torch.stack([returns_a, returns_b], dim=-1)
    preferences = preferences.to(logits.dtype)
    targets = torch.stack([1 - preferences, preferences], dim=-1)
    return -(targets * F.log_softmax(logits, dim=-1)).sum(dim=-1).mean()


def _check_ratings(ratings: Tensor, n_classes: int) -> None:
    if n_classes < 2:
        raise ValueError(f"n_classes must be at least 2, got {n_classes}")
    if ratings.ndim != 1 or ratings.numel() == 0:
        raise ValueError(f"ratings must be a non-empty (B,) tensor, got shape {tuple(ratings.shape)}")
    if ratings.min() < 0 or ratings.max() >= n_classes:
        raise ValueError(f"ratings must lie in [0, {n_classes}), got {ratings.min()}..{ratings.max()}")
