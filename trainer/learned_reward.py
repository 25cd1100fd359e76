"""The VecEnv wrapper that replaces the env's reward with the learned reward model's."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

# (obs (N, obs_dim), actions (N, act_dim)) -> rewards (N,)
RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class LearnedRewardVecEnv(VecEnvWrapper):
    """The learner sees only r̂(s, a); the env's own reward goes to `info["true_reward"]`.

    r̂ is evaluated on the observation the action was taken from, not the one it led to.
    `reward_fn` may be replaced between rollouts with `set_reward_fn`.
    """

    def __init__(self, venv: VecEnv, reward_fn: RewardFn) -> None:
        super().__init__(venv)
        self.reward_fn = reward_fn
        self._last_obs: np.ndarray | None = None
        self._actions: np.ndarray | None = None

    def set_reward_fn(self, reward_fn: RewardFn) -> None:
        self.reward_fn = reward_fn

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        self._last_obs = np.asarray(obs)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        obs, true_rewards, dones, infos = self.venv.step_wait()
        assert self._last_obs is not None and self._actions is not None, "step before reset"
        rewards = np.asarray(self.reward_fn(self._last_obs, self._actions), dtype=np.float32)
        for info, true_reward in zip(infos, true_rewards):
            info["true_reward"] = float(true_reward)
        self._last_obs = np.asarray(obs)
        return obs, rewards, dones, infos
