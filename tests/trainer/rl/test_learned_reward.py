"""The learner sees the learned reward only; the env's own reward stays in `info`."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnvWrapper

from trainer.rl.envs import make_vec_env
from trainer.rl.learned_reward import (
    CHUNK_STEPS,
    LearnedRewardVecEnv,
    RelabellingRolloutBuffer,
    RewardFn,
)

pytestmark = pytest.mark.slow  # every test here steps a real env under PPO


def constant_reward(value: float) -> RewardFn:
    def reward_fn(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        return np.full(len(obs), value, dtype=np.float32)

    return reward_fn


def state_reward(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    """Depends on both s and a, so a wrong step or an unclipped action changes it."""
    return (obs[:, 0] + 0.1 * obs[:, 8] - 0.3 * np.square(act).sum(axis=1)).astype(np.float32)


class PerStepReward(VecEnvWrapper):
    """The obvious reference: r̂ of (s, a) computed at every step."""

    def __init__(self, venv, reward_fn: RewardFn) -> None:  # type: ignore[no-untyped-def]
        super().__init__(venv)
        self.reward_fn = reward_fn

    def reset(self):  # type: ignore[no-untyped-def]
        self._obs = self.venv.reset()
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions
        self.venv.step_async(actions)

    def step_wait(self):  # type: ignore[no-untyped-def]
        obs, _, dones, infos = self.venv.step_wait()
        rewards = self.reward_fn(self._obs, self._actions)
        self._obs = obs
        return obs, rewards, dones, infos


def learned_ppo(env: LearnedRewardVecEnv, **kwargs) -> PPO:  # type: ignore[no-untyped-def]
    model = PPO("MlpPolicy", env, device="cpu", rollout_buffer_class=RelabellingRolloutBuffer, **kwargs)
    env.attach(model)
    return model


def first_rollout(model: PPO) -> PPO:
    """PPO's first rollout; the update after it reads the buffer and leaves it as it was."""
    model.learn(total_timesteps=model.n_steps * model.n_envs)
    return model


def test_steps_report_zero_and_keep_the_true_reward_in_info() -> None:
    venv = LearnedRewardVecEnv(make_vec_env("HalfCheetah-v5", {}, seed=0, n_envs=2), constant_reward(7.0))
    learned_ppo(venv, n_steps=8, batch_size=8)
    venv.reset()
    venv.step_async(np.full((2, 6), 0.5, dtype=np.float32))
    _, rewards, _, infos = venv.step_wait()
    assert rewards.tolist() == [0.0, 0.0]
    true_rewards = [info["true_reward"] for info in infos]
    assert all(isinstance(r, float) and r != 0.0 for r in true_rewards)
    venv.close()


def test_learning_without_the_relabelling_buffer_is_refused() -> None:
    venv = LearnedRewardVecEnv(make_vec_env("HalfCheetah-v5", {}, seed=0), constant_reward(1.0))
    plain = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    with pytest.raises(TypeError, match="RelabellingRolloutBuffer"):
        venv.attach(plain)
    with pytest.raises(RuntimeError, match="attach"):
        plain.learn(total_timesteps=64)
    unattached = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, device="cpu",
                     rollout_buffer_class=RelabellingRolloutBuffer)
    with pytest.raises(RuntimeError, match="attach"):
        unattached.learn(total_timesteps=64)
    venv.close()


def test_relabelled_rollout_equals_rewarding_every_step() -> None:
    # 100-step episodes put time-limit truncations (SB3's γ·V bootstrap) inside the rollout;
    # PPO's Gaussian actions leave [-1, 1], so the clip before r̂ matters too. 300 steps are
    # two whole background batches and a part one.
    kwargs = {"max_episode_steps": 100}
    settings = {"n_steps": 300, "batch_size": 60, "n_epochs": 1, "seed": 3}
    assert 300 % CHUNK_STEPS != 0
    reference_env = PerStepReward(make_vec_env("HalfCheetah-v5", kwargs, seed=0, n_envs=2), state_reward)
    reference = first_rollout(PPO("MlpPolicy", reference_env, device="cpu", **settings))
    env = LearnedRewardVecEnv(make_vec_env("HalfCheetah-v5", kwargs, seed=0, n_envs=2), state_reward)
    relabelled = first_rollout(learned_ppo(env, **settings))

    ref, got = reference.rollout_buffer, relabelled.rollout_buffer
    assert np.abs(got.actions).max() > 1.0  # unclipped in the buffer
    np.testing.assert_array_equal(got.observations, ref.observations)
    np.testing.assert_allclose(got.rewards, ref.rewards, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got.returns, ref.returns, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got.advantages, ref.advantages, rtol=1e-5, atol=1e-5)
    # And it is not trivially equal: r̂ really varies, and truncations were bootstrapped.
    assert np.std(got.rewards) > 0.01
    assert got.episode_starts.sum() >= 4
    env.close()


def test_a_swapped_reward_fn_labels_the_whole_next_rollout() -> None:
    venv = LearnedRewardVecEnv(make_vec_env("HalfCheetah-v5", {}, seed=0), constant_reward(1.0))
    model = learned_ppo(venv, n_steps=300, batch_size=60, n_epochs=1, seed=0)
    seen: list[np.ndarray] = []

    class SwapMidRollout(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == 200:  # after the first batch went to the background thread
                venv.set_reward_fn(constant_reward(-2.0))
            return True

        def _on_rollout_end(self) -> None:
            seen.append(model.rollout_buffer.rewards[:, 0].copy())

    model.learn(total_timesteps=600, callback=SwapMidRollout())
    assert np.all(seen[0] == 1.0)  # the reward in place as a rollout begins labels all of it
    assert np.all(seen[1] == -2.0)
    venv.close()


def test_monitor_logs_the_true_return() -> None:
    venv = LearnedRewardVecEnv(make_vec_env("HalfCheetah-v5", {}, seed=0), constant_reward(0.25))
    model = first_rollout(learned_ppo(venv, n_steps=1000, batch_size=100, n_epochs=1, seed=0))
    rewards = model.rollout_buffer.rewards[:, 0]
    # The last step is the time-limit truncation, where SB3 adds γ·V(terminal obs) to the reward.
    assert np.all(rewards[:-1] == 0.25) and rewards[-1] != 0.25
    # HalfCheetah episodes are 1000 steps: Monitor (under the swap) logged the env's own return.
    (episode,) = list(model.ep_info_buffer)
    assert episode["l"] == 1000
    assert episode["r"] != 0.25 * 1000
    venv.close()


def test_a_failing_reward_fn_fails_the_rollout_and_close_stops_the_thread() -> None:
    def broken(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        raise ValueError("reward model broke")

    venv = LearnedRewardVecEnv(make_vec_env("HalfCheetah-v5", {}, seed=0), broken)
    model = learned_ppo(venv, n_steps=256, batch_size=64, n_epochs=1, seed=0)
    with pytest.raises(ValueError, match="reward model broke"):
        model.learn(total_timesteps=256)
    assert any(t.name.startswith("relabel") for t in threading.enumerate())
    venv.close()
    assert not any(t.name.startswith("relabel") for t in threading.enumerate())


def test_reward_snapshot_equals_the_ensemble_and_does_not_follow_later_training() -> None:
    from trainer.rl.learned_reward import RewardSnapshot
    from run_settings.sections import RewardModelConfig
    from trainer.rl.reward_model import RewardEnsemble

    rng = np.random.default_rng(0)
    ensemble = RewardEnsemble(17, 6, RewardModelConfig(epochs=5), seed=1)
    obs, act = rng.normal(size=(7, 17)).astype(np.float32), rng.normal(size=(7, 6)).astype(np.float32)
    snapshot = RewardSnapshot.from_ensemble(ensemble)
    before = ensemble.predict_reward(obs, act)
    np.testing.assert_allclose(snapshot(obs, act), before, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(before, ensemble(torch_tensor(obs), torch_tensor(act)).mean(0).detach().numpy(), rtol=1e-5, atol=1e-6)
    assert snapshot(obs, act).shape == (7,) and snapshot(obs, act).dtype == np.float32

    seg_obs = rng.normal(size=(20, 5, 17)).astype(np.float32)
    seg_act = rng.normal(size=(20, 5, 6)).astype(np.float32)
    ensemble.train_ratings(seg_obs, seg_act, rng.integers(0, 2, size=20), 2, rng)
    assert not np.allclose(ensemble.predict_reward(obs, act), before)
    np.testing.assert_allclose(snapshot(obs, act), before, rtol=1e-5, atol=1e-6)


def torch_tensor(a: np.ndarray):  # type: ignore[no-untyped-def]
    import torch

    return torch.from_numpy(a)


def test_return_scaler_scales_as_vecnormalize_scales_the_env_reward() -> None:
    """The learned reward is scaled by the very rule VecNormalize applies to an env's reward."""
    from stable_baselines3.common.vec_env import VecNormalize

    from trainer.rl.learned_reward import ReturnScaler

    venv = make_vec_env("HalfCheetah-v5", {}, seed=3, n_envs=2)
    normalized = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=0.98)
    normalized.reset()
    rng = np.random.default_rng(0)
    raw, expected, starts = [], [], []
    start = np.ones(2, dtype=np.float32)
    for _ in range(1200):  # past a 1,000-step time limit, so episodes end and restart
        normalized.step_async(rng.uniform(-1, 1, size=(2, 6)).astype(np.float32))
        _, reward, dones, _ = normalized.step_wait()
        raw.append(normalized.get_original_reward())
        expected.append(reward)
        starts.append(start)
        start = dones.astype(np.float32)
    scaler = ReturnScaler(2, 0.98)
    scaled = scaler.scale(np.array(raw), np.array(starts))
    np.testing.assert_allclose(scaled, np.array(expected), rtol=1e-5)
    normalized.close()


def test_under_observation_normalisation_the_reward_sees_the_envs_own_observations() -> None:
    """VecNormalize above changes what the policy sees, never what r̂ is computed from."""
    from stable_baselines3.common.vec_env import VecNormalize

    seen: list[np.ndarray] = []

    def recording_reward(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        seen.append(obs.copy())
        return state_reward(obs, act)

    reward_env = LearnedRewardVecEnv(make_vec_env("HalfCheetah-v5", {}, seed=1, n_envs=2), recording_reward)
    policy_env = VecNormalize(reward_env, norm_obs=True, norm_reward=False)
    model = first_rollout(learned_ppo_on(policy_env, reward_env, n_steps=64, batch_size=64, n_epochs=1))
    buffer = model.rollout_buffer
    reference = make_vec_env("HalfCheetah-v5", {}, seed=1, n_envs=2)
    obs = reference.reset()
    # SB3's update leaves the buffer's own arrays flattened env-major: back to (steps, envs, dim).
    actions = np.clip(buffer.actions.reshape(2, 64, 6).swapaxes(0, 1), -1, 1)
    policy_obs = buffer.observations.reshape(2, 64, -1).swapaxes(0, 1)
    for t in range(64):  # the same actions from the same start: the env's own observations
        np.testing.assert_allclose(buffer.env_observations[t], obs, rtol=1e-5)
        obs, *_ = reference.step(actions[t])
    # the policy's observations were normalised, so they differ from those r̂ saw
    assert not np.allclose(policy_obs[5:], buffer.env_observations[5:])
    np.testing.assert_allclose(np.concatenate(seen), buffer.env_observations.reshape(128, -1), rtol=1e-6)
    policy_env.close()
    reference.close()


def learned_ppo_on(policy_env, reward_env: LearnedRewardVecEnv, **kwargs) -> PPO:  # type: ignore[no-untyped-def]
    model = PPO("MlpPolicy", policy_env, device="cpu", rollout_buffer_class=RelabellingRolloutBuffer, **kwargs)
    reward_env.attach(model)
    return model
