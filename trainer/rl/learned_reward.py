"""The learner's reward: r̂(s, a) from the reward model, in place of the env's own.

During a rollout the env's reward is hidden (steps report 0; the true reward goes to
`info["true_reward"]`). The PPO's rollout buffer (`RelabellingRolloutBuffer`) adds r̂ to
every reward just before stable-baselines3 computes returns and advantages from them. r̂ is
evaluated in batches of `CHUNK_STEPS` steps on a background thread while the rollout goes
on: one batched call costs a fraction of many single-row calls (docs/benchmarks.md,
"Reward model"), and torch releases the GIL in its kernels, so the learner only waits for
the last batch. One reward function labels each whole rollout: the one set when it began.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from trainer.rl.reward_model import mean_mlp_reward

# (obs (N, obs_dim), actions (N, act_dim)) -> rewards (N,)
RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

CHUNK_STEPS = 128
"""Rollout steps per background r̂ batch: big enough to batch well, small enough that the
last one (the learner waits for it) is short."""


class ReturnScaler:
    """Scales a reward by a running std of its discounted return: VecNormalize's reward rule.

    For a learned reward, whose scale changes with every retraining, this keeps PPO's targets
    in a steady range (as PbRL codebases do). State is a few numbers, checkpointed with the run.
    """

    def __init__(self, n_envs: int, gamma: float, *, clip: float = 10.0, epsilon: float = 1e-8) -> None:
        self.gamma, self.clip, self.epsilon = gamma, clip, epsilon
        self.returns = np.zeros(n_envs)
        self.rms = RunningMeanStd(shape=())

    def scale(self, rewards: np.ndarray, episode_starts: np.ndarray) -> np.ndarray:
        """(T, n_envs) rewards in step order -> the same scaled; `episode_starts[t]` marks a
        step that begins an episode (SB3's rollout-buffer flag)."""
        scaled = np.empty_like(rewards)
        for t in range(rewards.shape[0]):
            self.returns[episode_starts[t].astype(bool)] = 0.0
            self.returns = self.returns * self.gamma + rewards[t]
            self.rms.update(self.returns)
            scaled[t] = np.clip(rewards[t] / np.sqrt(self.rms.var + self.epsilon), -self.clip, self.clip)
        return scaled

    def state_dict(self) -> dict[str, Any]:
        return {"returns": self.returns.tolist(), "mean": float(self.rms.mean), "var": float(self.rms.var),
                "count": float(self.rms.count)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.returns = np.asarray(state["returns"], dtype=np.float64)
        self.rms.mean, self.rms.var, self.rms.count = (np.float64(state[k]) for k in ("mean", "var", "count"))


class LearnedRewardVecEnv(VecEnvWrapper):
    """Hides the env's reward from the learner; its `RelabellingRolloutBuffer` puts r̂ in its place.

    Each step reports reward 0 and keeps the env's own in `info["true_reward"]`. The env's own
    observation and the action it received are handed to the buffer at every step, so r̂ sees
    what the reward model was trained on even when a VecNormalize above normalises what the
    policy sees. SB3 adds γ·V(terminal obs) to the reward of a time-limit truncation;
    relabelling adds r̂ to the buffer, so that bootstrap survives. `reward_fn` may be swapped at
    any time: the one set when a rollout starts labels that whole rollout. With a `scaler`, r̂
    is scaled by it before PPO sees it.
    """

    def __init__(self, venv: VecEnv, reward_fn: RewardFn, *, scaler: ReturnScaler | None = None) -> None:
        super().__init__(venv)
        self.reward_fn = reward_fn
        self.scaler = scaler
        self.buffer: RelabellingRolloutBuffer | None = None
        self._last_obs: np.ndarray | None = None

    def set_reward_fn(self, reward_fn: RewardFn) -> None:
        self.reward_fn = reward_fn

    def attach(self, model: OnPolicyAlgorithm) -> None:
        """Have `model`'s rollout buffer add this env's r̂; call after building or loading it."""
        buffer = model.rollout_buffer
        if not isinstance(buffer, RelabellingRolloutBuffer):
            raise TypeError(
                f"the model's rollout buffer is a {type(buffer).__name__}: build it with "
                "rollout_buffer_class=RelabellingRolloutBuffer, or it learns from zeros"
            )
        buffer.reward_env = self
        self.buffer = buffer

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        self._last_obs = np.asarray(obs)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        if self.buffer is not None and self._last_obs is not None:
            self.buffer.record_env_step(self._last_obs, actions)
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self.buffer is None:
            raise RuntimeError(
                "LearnedRewardVecEnv reports reward 0 until its rollout buffer adds r̂: "
                "build the PPO with rollout_buffer_class=RelabellingRolloutBuffer and call env.attach(model)"
            )
        obs, true_rewards, dones, infos = self.venv.step_wait()
        for info, true_reward in zip(infos, true_rewards):
            info["true_reward"] = float(true_reward)
        # After an episode's end this is the next episode's first observation: what the next
        # action is taken from.
        self._last_obs = np.asarray(obs)
        return obs, np.zeros(self.num_envs, dtype=np.float32), dones, infos

    def close(self) -> None:
        if self.buffer is not None:
            self.buffer.close()
        super().close()


class RelabellingRolloutBuffer(RolloutBuffer):
    """SB3's rollout buffer, adding r̂(s, a) to each reward before returns and advantages.

    s is the env's own observation each action was taken from and a the action the env
    received, both handed over by LearnedRewardVecEnv. r̂ of each `CHUNK_STEPS` steps is
    computed on a background thread as soon as they are in.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        # Set by LearnedRewardVecEnv.attach once the model exists.
        self.reward_env: LearnedRewardVecEnv | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._chunks: list[tuple[int, int, Future[np.ndarray]]] = []
        self._reward_fn: RewardFn | None = None
        super().__init__(*args, **kwargs)

    def reset(self) -> None:
        super().reset()  # new arrays: r̂ still being computed for the last ones is dropped
        self.env_observations = np.zeros((self.buffer_size, self.n_envs, *self.obs_shape), dtype=np.float32)
        self.env_actions = np.zeros((self.buffer_size, self.n_envs, self.action_dim), dtype=np.float32)
        self._chunks = []
        # The reward fn in place as the rollout begins labels all of it.
        self._reward_fn = self.reward_env.reward_fn if self.reward_env is not None else None

    def record_env_step(self, obs: np.ndarray, actions: np.ndarray) -> None:
        """The env's own observation and received action of the step about to be added."""
        if self.pos < self.buffer_size:
            self.env_observations[self.pos] = np.asarray(obs).reshape(self.n_envs, *self.obs_shape)
            self.env_actions[self.pos] = np.asarray(actions).reshape(self.n_envs, self.action_dim)

    def add(self, *args: Any, **kwargs: Any) -> None:
        super().add(*args, **kwargs)
        if self.pos % CHUNK_STEPS == 0:
            self._submit_up_to(self.pos)

    def compute_returns_and_advantage(self, last_values: torch.Tensor, dones: np.ndarray) -> None:
        if self._reward_fn is None or self.reward_env is None:
            raise RuntimeError("no reward function: call LearnedRewardVecEnv.attach(model) before learning")
        self._submit_up_to(self.pos)
        learned = np.zeros((self.pos, self.n_envs), dtype=np.float32)
        for start, stop, rewards in self._chunks:
            learned[start:stop] = rewards.result()
        self._chunks = []
        if self.reward_env.scaler is not None:
            learned = self.reward_env.scaler.scale(learned, self.episode_starts[: self.pos]).astype(np.float32)
        self.rewards[: self.pos] += learned
        super().compute_returns_and_advantage(last_values=last_values, dones=dones)

    def _submit_up_to(self, stop: int) -> None:
        start = self._chunks[-1][1] if self._chunks else 0
        if stop <= start or self._reward_fn is None:
            return
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="relabel")
        # Rows [start, stop) are complete and stay as they are until the next reset.
        obs = self.env_observations[start:stop]
        actions = self.env_actions[start:stop]
        self._chunks.append((start, stop, self._executor.submit(self._rewards, self._reward_fn, obs, actions)))

    def _rewards(self, reward_fn: RewardFn, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        steps, n_envs = actions.shape[:2]
        rewards = reward_fn(obs.reshape(steps * n_envs, -1), actions.reshape(steps * n_envs, -1))
        return np.asarray(rewards, dtype=np.float32).reshape(steps, n_envs)

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None


class RewardSnapshot:
    """A frozen copy of a reward ensemble's weights: the learner's reward cannot change while
    the ensemble retrains in the background."""

    def __init__(self, layers: list[list[tuple[torch.Tensor, torch.Tensor]]]) -> None:
        self.layers = layers  # per member, (weight, bias) of each Linear

    @classmethod
    def from_ensemble(cls, ensemble: Any) -> RewardSnapshot:
        with torch.no_grad():
            return cls([[(w.detach().clone(), b.detach().clone()) for w, b in member] for member in ensemble.layer_params()])

    def __call__(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """(N, obs_dim), (N, act_dim) -> (N,) float32 mean reward over members."""
        with torch.inference_mode():
            return mean_mlp_reward(self.layers, obs, act)
