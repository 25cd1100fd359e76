"""Spearman's rank correlation, as the held-out check of a reward model uses it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trainer.rl.evaluation import spearman


def test_spearman_matches_hand_computed_values() -> None:
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([10.0, 30.0, 20.0])) == pytest.approx(0.5)
    assert spearman(np.arange(5.0), -np.arange(5.0) ** 3) == pytest.approx(-1.0)
    # Ties take their average rank: ranks (0.5, 0.5, 2) vs (0, 1, 2).
    x, y = np.array([1.0, 1.0, 2.0]), np.array([1.0, 2.0, 3.0])
    rx, ry = np.array([-0.5, -0.5, 1.0]), np.array([-1.0, 0.0, 1.0])
    assert spearman(x, y) == pytest.approx((rx @ ry) / np.sqrt((rx @ rx) * (ry @ ry)))
    assert math.isnan(spearman(np.ones(4), np.arange(4.0)))
    assert math.isnan(spearman(np.ones(1), np.ones(1)))
    with pytest.raises(ValueError, match="two"):
        spearman(np.ones(3), np.ones(4))


class _SumOfFirstFeature:
    """A stand-in ensemble of two members: r̂ = the first observation feature, and its double."""

    def member_segment_returns(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        returns = observations[:, :, 0].sum(axis=1)
        return np.stack([returns, 2 * returns])


def test_held_out_spearman_and_its_array_form_are_one_rule() -> None:
    from trainer.rl.evaluation import held_out_spearman, return_spearman
    from trainer.rl.segments import SegmentData

    rng = np.random.default_rng(0)
    observations, actions = rng.normal(size=(6, 4, 3)).astype(np.float32), np.zeros((6, 4, 2), np.float32)
    true = observations[:, :, 0].sum(axis=1) ** 3 + np.array([0.0, 0, 0, 0, 0, 50])  # the last one's rank moves
    segments = [SegmentData(o, a, np.zeros((4, 1)), np.zeros((4, 1)), float(t), env_step=0)
                for o, a, t in zip(observations, actions, true)]  # fmt: skip
    expected = spearman(observations[:, :, 0].sum(axis=1), true)
    assert expected < 1.0
    assert held_out_spearman(_SumOfFirstFeature(), segments) == pytest.approx(expected)
    assert return_spearman(_SumOfFirstFeature(), observations, actions, true) == pytest.approx(expected)
    assert math.isnan(return_spearman(_SumOfFirstFeature(), observations[:1], actions[:1], true[:1]))
