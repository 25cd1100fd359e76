"""The VecEnv wrapper that replaces the env's reward with the learned reward model's."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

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


class RewardSnapshot:
    """A frozen copy of a reward ensemble's weights, evaluated with plain numpy.

    PPO asks for r̂ once per env step, one row at a time; torch's per-call overhead made that
    cost about as much as the PPO step itself. Stacking the members' layers turns the whole
    ensemble into a few batched matmuls. Being a copy, it also guarantees the learner's
    reward cannot change mid-rollout while the ensemble retrains.
    """

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], negative_slope: float) -> None:
        # layers[j] = (W (M, in, out), b (M, 1, out)); LeakyReLU between, tanh at the end.
        self.layers = layers
        self.negative_slope = negative_slope

    @classmethod
    def from_ensemble(cls, ensemble: Any) -> RewardSnapshot:
        import torch

        members = list(ensemble.members)
        linears = [[m for m in member if isinstance(m, torch.nn.Linear)] for member in members]
        slopes = {m.negative_slope for member in members for m in member if isinstance(m, torch.nn.LeakyReLU)}
        assert len(slopes) == 1, "members must share one LeakyReLU slope"
        layers = []
        with torch.no_grad():
            for j in range(len(linears[0])):
                weight = np.stack([ls[j].weight.detach().numpy().T for ls in linears]).astype(np.float32)
                bias = np.stack([ls[j].bias.detach().numpy()[None, :] for ls in linears]).astype(np.float32)
                layers.append((weight, bias))
        return cls(layers, float(slopes.pop()))

    def __call__(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """(N, obs_dim), (N, act_dim) -> (N,) float32 mean reward over members."""
        h = np.concatenate([obs, act], axis=-1).astype(np.float32, copy=False)[None]  # (1, N, in)
        last = len(self.layers) - 1
        for j, (weight, bias) in enumerate(self.layers):
            h = np.matmul(h, weight) + bias  # (M, N, out)
            h = np.maximum(h, self.negative_slope * h) if j < last else np.tanh(h)
        return h[..., 0].mean(axis=0)
