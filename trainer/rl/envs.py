"""Gymnasium MuJoCo environments as the trainer uses them: gymnasium's own and DeepMind Control's."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import mujoco
import numpy as np

from app.environments import make_env, mujoco_model_data

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import DummyVecEnv

log = logging.getLogger(__name__)

# gymnasium's v5 models use an attribute that mujoco 4 deprecates; harmless, and noisy.
_KNOWN_HARMLESS = ("'settotalmass' is deprecated",)


def _mujoco_warning(message: str) -> None:
    level = logging.DEBUG if any(k in message for k in _KNOWN_HARMLESS) else logging.WARNING
    log.log(level, "mujoco: %s", message)


def route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings to logging, not to stderr and ./MUJOCO_LOG.TXT in the user's cwd."""
    mujoco.set_mju_user_warning(_mujoco_warning)


class PhysicsStateInfo(gym.Wrapper):
    """Puts the MuJoCo state the action was taken in (`qpos`, `qvel`) into `info`.

    Those states are all that is needed to re-render a segment later, off-screen. For one env
    stepped by hand (a policy's video); the trainer's vec envs are recorded by SegmentRecorder.
    """

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        data = mujoco_model_data(self.env)[1]
        qpos, qvel = data.qpos.copy(), data.qvel.copy()
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["qpos"], info["qvel"] = qpos, qvel
        return obs, float(reward), terminated, truncated, info


def env_dt(env_id: str, env_kwargs: dict[str, Any] | None = None) -> float:
    """Seconds of simulated time per env step (frame_skip × timestep)."""
    env = make_env(env_id, env_kwargs)
    try:
        return float(env.unwrapped.dt)  # type: ignore[attr-defined]
    finally:
        env.close()


def make_vec_env(env_id: str, env_kwargs: dict[str, Any], *, seed: int, n_envs: int = 1) -> DummyVecEnv:
    """Vectorised env; Monitor sits under the reward swap, so it records the true episode return.

    In-process (DummyVecEnv): the segment recorder reads each env's MuJoCo state directly.
    """
    # Here, not at the top: the clip process uses this module and needs no SB3 (nor torch).
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    def make(rank: int):  # type: ignore[no-untyped-def]
        def _init() -> gym.Env:
            env = Monitor(make_env(env_id, env_kwargs))
            env.reset(seed=seed + rank)
            env.action_space.seed(seed + rank)
            return env

        return _init

    venv = DummyVecEnv([make(i) for i in range(n_envs)])
    venv.seed(seed)
    return venv


def obs_act_dims(venv: DummyVecEnv) -> tuple[int, int]:
    obs_shape = venv.observation_space.shape
    act_shape = venv.action_space.shape
    assert obs_shape is not None and act_shape is not None
    return int(np.prod(obs_shape)), int(np.prod(act_shape))
