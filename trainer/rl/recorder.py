"""Cutting the agent's own experience into segments to query about, as PPO collects it: a
stable-baselines3 VecEnvWrapper (kept apart from SegmentData, so that the clip process and the
store load no SB3 or torch)."""

from __future__ import annotations

from collections import deque

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from app.environments import mujoco_model_data
from trainer.rl.segments import SegmentData


class SegmentRecorder(VecEnvWrapper):
    """Records every step and cuts non-overlapping segments of `segment_steps` steps.

    Sits below the learned-reward wrapper, so the rewards it sees are the env's own. It reads
    the MuJoCo state each action is taken in (what re-rendering needs) from the envs
    themselves, so they must live in this process: a DummyVecEnv underneath. Segments never
    cross an episode boundary. The newest `pool_size` segments are kept as candidates.
    `steps_seen` is the env steps the run made before this recorder (a resumed run's), so each
    segment's `env_step` counts the run's steps, not this process's.
    """

    def __init__(self, venv: VecEnv, *, segment_steps: int, pool_size: int, steps_seen: int = 0) -> None:
        super().__init__(venv)
        base = venv.unwrapped
        if not isinstance(base, DummyVecEnv):
            raise TypeError(
                f"SegmentRecorder reads MuJoCo states from the envs, so it needs a DummyVecEnv underneath, "
                f"not a {type(base).__name__}"
            )
        self.segment_steps = segment_steps
        self.pool: deque[SegmentData] = deque(maxlen=pool_size)
        self.steps_seen = steps_seen
        # Fixed for an env's life: gymnasium's MujocoEnv and dm_control reset their MjData in place.
        self._physics = [mujoco_model_data(env)[1] for env in base.envs]
        n, k = venv.num_envs, segment_steps
        obs_dim = int(np.prod(venv.observation_space.shape or ()))
        act_dim = int(np.prod(venv.action_space.shape or ()))
        nq, nv = self._physics[0].qpos.size, self._physics[0].qvel.size
        # Per env, the segment being recorded; `_filled[i]` of its k rows are in.
        self._obs = np.zeros((n, k, obs_dim), dtype=np.float32)
        self._act = np.zeros((n, k, act_dim), dtype=np.float32)
        self._qpos = np.zeros((n, k, nq))
        self._qvel = np.zeros((n, k, nv))
        self._rewards = np.zeros((n, k))
        self._filled = [0] * n
        self._last_obs: np.ndarray | None = None

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        self._last_obs = np.asarray(obs)
        self._filled = [0] * self.num_envs
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        assert self._last_obs is not None, "step before reset"
        for i, physics in enumerate(self._physics):
            t = self._filled[i]
            self._obs[i, t] = self._last_obs[i]
            self._act[i, t] = actions[i]
            self._qpos[i, t] = physics.qpos
            self._qvel[i, t] = physics.qvel
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        self.steps_seen += self.num_envs
        for i in range(self.num_envs):
            self._rewards[i, self._filled[i]] = rewards[i]
            self._filled[i] += 1
            if self._filled[i] == self.segment_steps:
                self.pool.append(self._cut(i))
                self._filled[i] = 0
            elif dones[i]:
                self._filled[i] = 0  # the next step starts a new episode
        self._last_obs = np.asarray(obs)
        return obs, rewards, dones, infos

    def _cut(self, i: int) -> SegmentData:
        return SegmentData(
            observations=self._obs[i].copy(),
            actions=self._act[i].copy(),
            qpos=self._qpos[i].copy(),
            qvel=self._qvel[i].copy(),
            true_return=float(self._rewards[i].sum()),
            env_step=self.steps_seen,
        )

    def newest(self, n: int) -> tuple[int, list[SegmentData]]:
        """The pool's newest n segments (they show the current policy), and the pool index of the first."""
        n = min(n, len(self.pool))
        offset = len(self.pool) - n
        return offset, list(self.pool)[offset:]

    def take(self, indices: list[int]) -> list[SegmentData]:
        """Remove and return the pool's segments at `indices`, in that order, so none is queried twice."""
        segments = list(self.pool)
        chosen = set(indices)
        self.pool.clear()
        self.pool.extend(s for j, s in enumerate(segments) if j not in chosen)
        return [segments[j] for j in indices]
