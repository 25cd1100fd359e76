"""The learner sees the learned reward only; the env's own reward stays in `info`."""

from __future__ import annotations

import numpy as np
from stable_baselines3 import PPO

from trainer.envs import make_vec_env
from trainer.learned_reward import LearnedRewardVecEnv


def constant_reward(value: float):
    def reward_fn(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        return np.full(len(obs), value, dtype=np.float32)

    return reward_fn


def test_step_returns_the_learned_reward_and_keeps_the_true_one_in_info() -> None:
    seen: list[tuple[np.ndarray, np.ndarray]] = []

    def reward_fn(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        seen.append((obs.copy(), act.copy()))
        return np.full(len(obs), 7.0, dtype=np.float32)

    venv = LearnedRewardVecEnv(make_vec_env("HalfCheetah-v5", {}, seed=0, n_envs=2), reward_fn)
    first_obs = venv.reset()
    actions = np.full((2, 6), 0.5, dtype=np.float32)
    venv.step_async(actions)
    _, rewards, _, infos = venv.step_wait()

    assert rewards.tolist() == [7.0, 7.0]
    true_rewards = [info["true_reward"] for info in infos]
    assert all(isinstance(r, float) for r in true_rewards)
    assert all(r != 7.0 for r in true_rewards)
    # r̂ is evaluated on the observation the action was taken from.
    np.testing.assert_array_equal(seen[0][0], first_obs)
    np.testing.assert_array_equal(seen[0][1], actions)
    venv.close()


def test_reward_fn_can_be_swapped() -> None:
    venv = LearnedRewardVecEnv(make_vec_env("HalfCheetah-v5", {}, seed=0), constant_reward(1.0))
    venv.reset()
    venv.step_async(np.zeros((1, 6), dtype=np.float32))
    assert venv.step_wait()[1].tolist() == [1.0]
    venv.set_reward_fn(constant_reward(-2.0))
    venv.step_async(np.zeros((1, 6), dtype=np.float32))
    assert venv.step_wait()[1].tolist() == [-2.0]
    venv.close()


def test_ppo_rollout_buffer_holds_only_learned_rewards_and_monitor_the_true_return() -> None:
    venv = LearnedRewardVecEnv(make_vec_env("HalfCheetah-v5", {}, seed=0), constant_reward(0.25))
    model = PPO("MlpPolicy", venv, n_steps=1000, batch_size=100, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=1000)
    rewards = model.rollout_buffer.rewards[:, 0]
    # The last step is the time-limit truncation, where SB3 adds γ·V(terminal obs) to the reward.
    assert np.all(rewards[:-1] == 0.25)
    # HalfCheetah episodes are 1000 steps: Monitor (under the swap) logged the env's own return.
    (episode,) = list(model.ep_info_buffer)
    assert episode["l"] == 1000
    assert episode["r"] != 0.25 * 1000
    venv.close()


def test_reward_snapshot_equals_the_ensemble_and_does_not_follow_later_training() -> None:
    from trainer.learned_reward import RewardSnapshot
    from trainer.reward_model import RewardEnsemble, RewardModelConfig

    rng = np.random.default_rng(0)
    ensemble = RewardEnsemble(17, 6, RewardModelConfig(epochs=5), seed=1)
    obs, act = rng.normal(size=(7, 17)).astype(np.float32), rng.normal(size=(7, 6)).astype(np.float32)
    snapshot = RewardSnapshot.from_ensemble(ensemble)
    before = ensemble.predict_reward(obs, act)
    np.testing.assert_allclose(snapshot(obs, act), before, rtol=1e-5, atol=1e-6)
    assert snapshot(obs, act).shape == (7,) and snapshot(obs, act).dtype == np.float32

    seg_obs = rng.normal(size=(20, 5, 17)).astype(np.float32)
    seg_act = rng.normal(size=(20, 5, 6)).astype(np.float32)
    ensemble.train_ratings(seg_obs, seg_act, rng.integers(0, 2, size=20), 2, rng)
    assert not np.allclose(ensemble.predict_reward(obs, act), before)
    np.testing.assert_allclose(snapshot(obs, act), before, rtol=1e-5, atol=1e-6)
