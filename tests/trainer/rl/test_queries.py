"""Which candidates are asked about: the one rule for live and dataset runs (trainer.rl.queries)."""

import numpy as np

from trainer.rl.queries import pick_pairs, pick_ratings
from trainer.rl.segments import SegmentData


class FixedReturns:
    """An ensemble stand-in whose members predict given returns for the candidates, in order."""

    def __init__(self, returns: np.ndarray) -> None:
        self.returns = returns

    def member_segment_returns(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        assert observations.shape[0] == self.returns.shape[1]
        return self.returns


def candidates(n: int) -> list[SegmentData]:
    return [SegmentData(np.zeros((3, 2), np.float32), np.zeros((3, 1), np.float32), np.zeros((3, 1)),
                        np.zeros((3, 1)), 0.0, env_step=3 * (i + 1)) for i in range(n)]  # fmt: skip


def test_uniform_ratings_are_distinct_draws_scored_zero() -> None:
    chosen, scores = pick_ratings(FixedReturns(np.zeros((2, 6))), candidates(6), 4, "uniform", np.random.default_rng(0))  # type: ignore[arg-type]
    assert len(set(chosen.tolist())) == 4 and set(chosen.tolist()) <= set(range(6))
    np.testing.assert_array_equal(scores, np.zeros(4))


def test_disagreement_takes_the_candidates_the_members_disagree_on_most() -> None:
    # Members agree on 0 and 2, disagree by 1 on 1 and by 3 on 3.
    returns = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 2.0, 1.0, 6.0]])
    chosen, scores = pick_ratings(FixedReturns(returns), candidates(4), 2, "disagreement", np.random.default_rng(0))  # type: ignore[arg-type]
    assert chosen.tolist() == [3, 1]
    np.testing.assert_allclose(scores, [3.0, 1.0])


def test_pairs_are_disjoint_and_at_most_half_the_candidates() -> None:
    returns = np.random.default_rng(1).normal(size=(3, 7))
    pairs, scores = pick_pairs(FixedReturns(returns), candidates(7), 5, "disagreement", np.random.default_rng(0))  # type: ignore[arg-type]
    assert pairs.shape == (3, 2) and scores.shape == (3,)
    assert len(set(pairs.ravel().tolist())) == 6
    assert list(scores) == sorted(scores, reverse=True)
