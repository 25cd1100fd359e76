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
