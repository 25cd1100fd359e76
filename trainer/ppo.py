"""stable-baselines3 PPO built from a PPOConfig: one place, so every run and benchmark agree."""

from __future__ import annotations

from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv

from trainer.config import PPOConfig


def make_ppo(env: VecEnv, config: PPOConfig, *, seed: int) -> PPO:
    """PPO with an MLP policy on `env`; `n_steps` is per env, as in SB3."""
    return PPO(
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
        verbose=0,
    )
