"""stable-baselines3 PPO built from a PPOConfig: one place, so every run and benchmark agree."""

from __future__ import annotations

from pathlib import Path

from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv

from trainer.config import PPOConfig


def make_ppo(
    env: VecEnv, config: PPOConfig, *, seed: int, rollout_buffer_class: type[RolloutBuffer] | None = None
) -> PPO:
    """PPO with an MLP policy on `env`; `n_steps` is per env, as in SB3.

    `rollout_buffer_class`: SB3's RolloutBuffer unless given (the trainer gives
    trainer.rl.learned_reward.RelabellingRolloutBuffer).
    """
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=max(1, config.n_steps // env.num_envs),
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        learning_rate=config.learning_rate,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=config.clip_range,
        ent_coef=config.ent_coef,
        seed=seed,
        device=config.device,
        rollout_buffer_class=rollout_buffer_class,
        verbose=0,
    )
    return without_log_folder(model)


def load_ppo(
    path: Path, env: VecEnv, config: PPOConfig, *, rollout_buffer_class: type[RolloutBuffer] | None = None
) -> PPO:
    """A saved PPO (policy, optimizer, step count) on `env`; `rollout_buffer_class` replaces the saved one."""
    overrides = {} if rollout_buffer_class is None else {"rollout_buffer_class": rollout_buffer_class}
    return without_log_folder(PPO.load(path, env=env, device=config.device, **overrides))


def without_log_folder(model: PPO) -> PPO:
    """Give `model` a logger with no outputs.

    Left alone, SB3 makes a logger at every `learn()` and with it an empty SB3-<timestamp>
    folder in the temp directory: a trainer that runs for weeks would leave thousands. The
    run's metrics go to the database instead (trainer.store.log_metrics).
    """
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model
