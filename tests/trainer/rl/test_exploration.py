"""The state-entropy reward of a run's exploration: far-off states earn more."""

from __future__ import annotations

import numpy as np

from trainer.rl import exploration
from trainer.rl.exploration import state_entropy_reward


def test_each_state_earns_its_distance_to_its_kth_nearest_other_state() -> None:
    states = np.array([[0.0], [1.0], [3.0], [7.0]])
    actions = np.zeros((4, 2))
    # Nearest others: 0 -> 1, 3, 7; 1 -> 0 (1), 3 (2), 7; 3 -> 1 (2), 0 (3), 7 (4); 7 -> 3 (4), 1, 0.
    assert state_entropy_reward(states, actions, k=1).tolist() == [1.0, 1.0, 2.0, 4.0]
    assert state_entropy_reward(states, actions, k=2).tolist() == [3.0, 2.0, 3.0, 6.0]


def test_a_state_far_from_a_crowd_earns_more_than_any_state_in_it() -> None:
    rng = np.random.default_rng(0)
    crowd = rng.normal(0.0, 0.1, size=(200, 24))
    lone = np.full((1, 24), 3.0)
    rewards = state_entropy_reward(np.vstack([crowd, lone]), np.zeros((201, 6)))
    assert rewards.dtype == np.float32 and rewards.shape == (201,)
    assert rewards[-1] > rewards[:-1].max()


def test_fewer_states_than_neighbours_count_the_farthest_and_one_alone_earns_nothing() -> None:
    assert state_entropy_reward(np.array([[0.0], [2.0], [5.0]]), np.zeros((3, 1))).tolist() == [5.0, 3.0, 5.0]
    assert state_entropy_reward(np.array([[4.0]]), np.zeros((1, 1))).tolist() == [0.0]


def test_a_batch_larger_than_one_block_gets_the_same_rewards_as_a_direct_count(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(exploration, "_BLOCK_ROWS", 7)
    states = np.random.default_rng(1).normal(size=(30, 3))
    distances = np.linalg.norm(states[:, None] - states[None], axis=-1)
    expected = np.sort(distances, axis=1)[:, 5]  # column 0 is the state itself
    np.testing.assert_allclose(state_entropy_reward(states, np.zeros((30, 1))), expected, rtol=1e-5)
