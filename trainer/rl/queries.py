"""Which candidate segments to ask people about, by a run's query selection: the one rule for a
live run's candidate pool (trainer.worker) and a dataset's segments (trainer.dataset_run).

The scores are trainer.rl.selection's, from the reward ensemble's predicted segment returns.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from trainer.rl.segments import SegmentData, stack_segments
from trainer.rl.selection import (
    class_probabilities,
    preference_disagreement,
    preference_entropy,
    rating_disagreement,
    rating_entropy,
    select_class_balanced,
    select_top,
    select_uniform,
)

if TYPE_CHECKING:
    from trainer.rl.reward_model import RewardEnsemble

Labelled = tuple[np.ndarray, np.ndarray, np.ndarray]
"""The segments the ensemble was trained on with their ratings: observations (L, k, obs_dim),
actions (L, k, act_dim), ratings (L,)."""


def pick_ratings(
    ensemble: RewardEnsemble, candidates: list[SegmentData], needed: int, selection: str, rng: np.random.Generator,
    *, labelled: Labelled | None = None, n_classes: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Up to `needed` candidates to rate: their indices and their scores (0 where uniform).

    "uniform" draws at random; "disagreement" takes the highest std of the members' returns;
    "entropy" and "balanced" need `labelled` ratings to place the class boundaries, and take
    disagreement until there are some.
    """
    if selection == "uniform":
        chosen = select_uniform(len(candidates), needed, rng)
        return chosen, np.zeros(len(chosen))
    returns = ensemble.member_segment_returns(*stack_segments(candidates))  # (M, N)
    scores = rating_disagreement(returns)
    if selection in ("entropy", "balanced") and labelled is not None:
        observations, actions, ratings = labelled
        assert n_classes is not None
        labelled_returns = ensemble.member_segment_returns(observations, actions)
        args = (returns, labelled_returns, ratings, n_classes, ensemble.config.k)
        if selection == "entropy":
            scores = rating_entropy(*args)
            chosen = select_top(scores, needed)
        else:
            chosen = select_class_balanced(scores, class_probabilities(*args).argmax(axis=1), needed)
    else:  # disagreement, and entropy or balanced before the first labels have placed boundaries
        chosen = select_top(scores, needed)
    return chosen, scores[chosen]


def pick_pairs(
    ensemble: RewardEnsemble, candidates: list[SegmentData], needed: int, selection: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Up to `needed` pairs of candidates to compare: (n, 2) indices and their scores.

    The candidates are paired at random into disjoint pairs; "uniform" draws among the pairs,
    "entropy" and "disagreement" rank them by the ensemble's P(a ≻ b).
    """
    order = rng.permutation(len(candidates))
    pairs = order[: len(order) // 2 * 2].reshape(-1, 2)
    if selection == "uniform":
        chosen = select_uniform(len(pairs), needed, rng)
        return pairs[chosen], np.zeros(len(chosen))
    returns = ensemble.member_segment_returns(*stack_segments(candidates))
    score = preference_entropy if selection == "entropy" else preference_disagreement
    scores = score(returns[:, pairs[:, 0]], returns[:, pairs[:, 1]])
    chosen = select_top(scores, needed)
    return pairs[chosen], scores[chosen]
