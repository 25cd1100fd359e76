"""The in-process synthetic feedback loop: budget, retraining, the learner's reward, true returns."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trainer.config import PPOConfig
from trainer.rl.learned_reward import RewardSnapshot
from trainer.rl.reward_model import RewardEnsemble, RewardModelConfig
from research.synthetic import SyntheticConfig, run_synthetic, spearman

# Tiny and quick; the loop is the same as at the benchmark's size. Two env copies × 256 steps
# make a 512-step rollout; HalfCheetah's 1,000-step episodes end once per copy by 2,048 steps.
TINY = dict(
    env_id="HalfCheetah-v5",
    total_steps=2048,
    n_envs=2,
    label_budget=12,
    labels_per_round=5,
    first_feedback_steps=512,
    feedback_every=512,
    ppo=PPOConfig(n_steps=512, batch_size=256, n_epochs=1),
    reward=RewardModelConfig(hidden_size=32, n_hidden_layers=2, epochs=5),
)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def rating_result():
    return run_synthetic(SyntheticConfig(feedback="rating", n_classes=3, **TINY), np.random.default_rng(0))


@pytest.fixture(scope="module")
def preference_result():
    return run_synthetic(SyntheticConfig(feedback="preference", **TINY), np.random.default_rng(0))


@pytest.mark.parametrize("which", ["rating_result", "preference_result"])
def test_labels_respect_the_budget_and_the_schedule(which: str, request: pytest.FixtureRequest) -> None:
    result = request.getfixturevalue(which)
    # Rounds at 512, 1024 and 1536 steps ask 5, 5 and the budget's last 2; none at 2048.
    assert [r.env_steps for r in result.rounds] == [512, 1024, 1536]
    assert [r.queries for r in result.rounds] == [5, 5, 2]
    assert result.queries_asked == 12 and result.labels_used == 12
    assert [row.labels_used for row in result.rows] == [5, 10, 12, 12]
    assert [row.env_steps for row in result.rows] == [512, 1024, 1536, 2048]
    assert sum(r.labels for r in result.rounds) == result.rounds[-1].labels_total == 12


@pytest.mark.parametrize("which", ["rating_result", "preference_result"])
def test_reward_model_retrains_every_round_and_reports_accuracy(which: str, request: pytest.FixtureRequest) -> None:
    result = request.getfixturevalue(which)
    reports = [r.report for r in result.rounds]
    assert all(report is not None for report in reports)
    assert [report.n_labels for report in reports] == [5, 10, 12]
    assert all(0.0 <= report.accuracy <= 1.0 and math.isfinite(report.loss) for report in reports)
    assert all(0.0 <= row.reward_accuracy <= 1.0 for row in result.rows)
    assert -1.0 <= result.rows[-1].reward_spearman <= 1.0


def test_class_counts_cover_every_label(rating_result, preference_result) -> None:
    ratings = rating_result.rounds[-1].class_counts
    assert len(ratings) == 3 and sum(ratings) == 12
    a_better, b_better, equal = preference_result.rounds[-1].class_counts
    assert a_better + b_better + equal == 12


@pytest.mark.parametrize("which", ["rating_result", "preference_result"])
def test_rollout_buffer_holds_the_learned_reward_not_the_envs(which: str, request: pytest.FixtureRequest) -> None:
    result = request.getfixturevalue(which)
    buffer = result.model.rollout_buffer
    n_steps, n_envs = buffer.rewards.shape
    # PPO's training pass flattened observations and actions env-major (SB3's swap_and_flatten);
    # rewards and episode starts keep their (n_steps, n_envs) layout.
    assert buffer.generator_ready
    obs = buffer.observations.reshape(n_envs * n_steps, -1)
    # The env got the clipped actions; the buffer keeps the policy's raw samples.
    space = result.model.action_space
    act = np.clip(buffer.actions.reshape(n_envs * n_steps, -1), space.low, space.high)
    expected = result.snapshot(obs, act)
    rewards = buffer.rewards.T.reshape(-1)
    # SB3 adds γ·V(terminal obs) to the reward of a time-limit truncation: leave those steps out.
    truncated = np.zeros_like(buffer.rewards, dtype=bool)
    truncated[:-1] = buffer.episode_starts[1:] > 0
    keep = ~truncated.T.reshape(-1)
    assert keep.sum() == n_envs * n_steps - 2  # one truncation per env copy in the last rollout
    np.testing.assert_allclose(rewards[keep], expected[keep], rtol=1e-5, atol=1e-6)
    # ...and the reward it saw is the retrained one, not the initial ensemble's.
    initial = RewardSnapshot.from_ensemble(RewardEnsemble(obs.shape[1], act.shape[1], TINY["reward"], seed=0))
    assert not np.allclose(initial(obs, act), expected, atol=1e-3)
    assert np.all(np.abs(rewards[keep]) <= 1.0)  # tanh output, unlike HalfCheetah's reward


@pytest.mark.parametrize("which", ["rating_result", "preference_result"])
def test_true_episode_returns_are_recorded(which: str, request: pytest.FixtureRequest) -> None:
    result = request.getfixturevalue(which)
    # Each of the two copies ends its first 1,000-step episode in the last rollout (1,536–2,048).
    assert [row.episodes for row in result.rows] == [0, 0, 0, 2]
    assert all(math.isnan(row.true_return) for row in result.rows[:3])
    # Monitor sits under the reward swap: these are HalfCheetah's own returns.
    episodes = list(result.model.ep_info_buffer)
    assert len(episodes) == 2 and all(e["l"] == 1000 for e in episodes)
    assert result.rows[-1].true_return == pytest.approx(np.mean([e["r"] for e in episodes]))
    assert result.rows[-1].true_return_last100 == pytest.approx(result.rows[-1].true_return)


def test_true_reward_ceiling_runs_without_a_reward_model() -> None:
    config = SyntheticConfig(feedback="true-reward", **TINY)
    result = run_synthetic(config, np.random.default_rng(0))
    assert result.rounds == [] and result.ensemble is None and result.snapshot is None
    assert [row.labels_used for row in result.rows] == [0, 0, 0, 0]
    assert result.rows[-1].episodes == 2 and math.isfinite(result.rows[-1].true_return)
    # PPO on the env's own reward: the buffer's rewards are HalfCheetah's, not bounded by tanh.
    assert np.abs(result.model.rollout_buffer.rewards).max() > 1.0


def test_a_short_pool_leaves_queries_due_for_later_rounds() -> None:
    # 8 pairs due at 512 steps but only 10 segments (5 pairs) in the pool: the other 3 are due
    # at the next round (1,536 steps), which then asks 11 and finds 10 pairs among 20 segments.
    config = SyntheticConfig(
        feedback="preference",
        **{**TINY, "total_steps": 1536, "label_budget": 16, "labels_per_round": 8, "feedback_every": 1024},
    )
    result = run_synthetic(config, np.random.default_rng(1))
    assert [(r.env_steps, r.queries) for r in result.rounds] == [(512, 5), (1536, 10)]
    assert result.queries_asked == 15


def test_skipped_queries_count_against_the_budget_but_train_nothing() -> None:
    from research.teachers import RatingNoise

    # A teacher that skips everything: every query is asked, none becomes a label.
    config = SyntheticConfig(
        feedback="rating", n_classes=2, rating_noise=RatingNoise(skip_below=1e9), **{**TINY, "total_steps": 1024}
    )
    result = run_synthetic(config, np.random.default_rng(0))
    assert result.queries_asked == 10 and result.labels_used == 0
    assert all(r.report is None for r in result.rounds)
    assert all(math.isnan(row.reward_accuracy) for row in result.rows)


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match="n_classes"):
        SyntheticConfig("HalfCheetah-v5", feedback="rating")
    with pytest.raises(ValueError, match="feedback"):
        SyntheticConfig("HalfCheetah-v5", feedback="demonstration")
    with pytest.raises(ValueError, match="n_envs"):
        SyntheticConfig("HalfCheetah-v5", feedback="preference", n_envs=3)
    with pytest.raises(ValueError, match="rating range"):
        SyntheticConfig("CartPole-v1", feedback="rating", n_classes=2).teacher_range()
    assert SyntheticConfig("HalfCheetah-v5", feedback="rating", n_classes=5).condition == "rating-n5"


def test_spearman_matches_hand_computed_values() -> None:
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([10.0, 30.0, 20.0])) == pytest.approx(0.5)
    assert spearman(np.arange(5.0), -np.arange(5.0) ** 3) == pytest.approx(-1.0)
    # Ties take their average rank: ranks (0.5, 0.5, 2) vs (0, 1, 2).
    x, y = np.array([1.0, 1.0, 2.0]), np.array([1.0, 2.0, 3.0])
    rx, ry = np.array([-0.5, -0.5, 1.0]), np.array([-1.0, 0.0, 1.0])
    assert spearman(x, y) == pytest.approx((rx @ ry) / np.sqrt((rx @ rx) * (ry @ ry)))
    assert math.isnan(spearman(np.ones(4), np.arange(4.0)))
    assert math.isnan(spearman(np.ones(1), np.ones(1)))


@pytest.mark.parametrize("feedback", ["rating", "preference"])
def test_learned_reward_ranks_unseen_halfcheetah_segments_like_the_true_reward(feedback: str) -> None:
    # After a few rounds, predicted returns of unlabelled pool segments correlate with their true
    # returns (the smoke criterion). Short 5-step segments give many labels in few steps.
    # Measured: 0.72–0.85 after the last of 8 rounds over seeds 0–3 (0.5 is passed by round 5 or 6).
    config = SyntheticConfig(
        feedback=feedback,
        n_classes=4 if feedback == "rating" else None,
        **{
            **TINY,
            "segment_steps": 5,
            "total_steps": 4096,
            "label_budget": 320,
            "labels_per_round": 40,
            "candidates_multiple": 1,
            "reward": RewardModelConfig(hidden_size=64, n_hidden_layers=2, epochs=30),
        },
    )
    result = run_synthetic(config, np.random.default_rng(0))
    assert result.rounds[-1].labels_total == 320
    assert result.rows[-1].reward_spearman > 0.5, [r.reward_spearman for r in result.rounds]
