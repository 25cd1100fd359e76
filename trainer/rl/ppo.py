"""stable-baselines3 PPO built from a PPOConfig: one place, so every run and benchmark agree."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from run_settings.sections import PPOConfig
from trainer.rl.ppo_update import CompiledLossPPO

_ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


def policy_kwargs(config: PPOConfig) -> dict[str, Any]:
    """SB3 MlpPolicy settings: separate policy and value networks of `config.net_arch`."""
    layers = list(config.net_arch)
    kwargs: dict[str, Any] = dict(
        net_arch=dict(pi=layers, vf=list(layers)),
        activation_fn=_ACTIVATIONS[config.activation],
        log_std_init=config.log_std_init,
        ortho_init=config.ortho_init,
    )
    if config.fused_adam:
        # Given any optimizer_kwargs, SB3 no longer sets its Adam eps of 1e-5 itself.
        kwargs["optimizer_kwargs"] = dict(eps=1e-5, fused=True)
    return kwargs


def use_torch_settings(config: PPOConfig) -> None:
    """Set the process-wide torch settings `config` names, before PPO runs: its threads and
    whether torch.distributions checks its arguments (torch's own default: on)."""
    torch.set_num_threads(config.torch_threads)
    torch.distributions.Distribution.set_default_validate_args(config.distribution_checks)
    if config.compile_loss:
        # Compile in this process: a pool of compile workers would outlive the one compile a
        # run needs and hold memory beside the clip process.
        import torch._inductor.config as inductor_config

        inductor_config.compile_threads = 1


def ppo_class(config: PPOConfig) -> type[PPO]:
    """SB3's PPO, or with `compile_loss` its subclass whose update runs compiled."""
    return CompiledLossPPO if config.compile_loss else PPO


def require_finite(model: PPO) -> None:
    """Fail loudly once PPO has diverged: with the distribution checks off nothing else stops a
    policy whose weights went NaN or infinite, and its rollouts would be noise from then on."""
    for name, parameter in model.policy.named_parameters():
        if not bool(torch.isfinite(parameter).all()):
            raise FloatingPointError(
                f"PPO diverged: policy parameter {name} is not finite at {model.num_timesteps:,} env steps"
            )


def normalize_for_ppo(venv: VecEnv, config: PPOConfig, *, learned_reward: bool) -> VecEnv:
    """`venv` under SB3's VecNormalize where the config normalises, else as it is.

    VecNormalize scales the env's reward; under a learned reward that reward is hidden (0), so
    r̂ is scaled by the relabelling buffer's ReturnScaler instead (same rule).
    """
    norm_reward = config.normalize_reward and not learned_reward
    if not (config.normalize_observations or norm_reward):
        return venv
    return VecNormalize(venv, norm_obs=config.normalize_observations, norm_reward=norm_reward, gamma=config.gamma)


def clip_range(config: PPOConfig) -> float | LinearSchedule:
    """PPO's clip range, or its schedule: SB3 calls a schedule with the share of the run's steps
    still to come, so over a resume it goes on from where it was."""
    if config.clip_schedule == "linear":
        return LinearSchedule(config.clip_range, 0.0, 1.0)
    return config.clip_range


def make_ppo(
    env: VecEnv, config: PPOConfig, *, seed: int, rollout_buffer_class: type[RolloutBuffer] | None = None
) -> PPO:
    """PPO with an MLP policy on `env`; `config.n_steps` is the rollout over all of its envs.

    `rollout_buffer_class`: SB3's RolloutBuffer unless given (the trainer gives
    trainer.rl.learned_reward.RelabellingRolloutBuffer).
    """
    model = ppo_class(config)(
        "MlpPolicy",
        env,
        n_steps=max(1, config.n_steps // env.num_envs),
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        learning_rate=config.learning_rate,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=clip_range(config),
        ent_coef=config.ent_coef,
        use_sde=config.use_sde,
        sde_sample_freq=config.sde_sample_freq,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        policy_kwargs=policy_kwargs(config),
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
    overrides: dict[str, Any] = {} if rollout_buffer_class is None else {"rollout_buffer_class": rollout_buffer_class}
    if config.compile_loss:  # the config decides, not a fallback the saved run had made
        overrides["compile_loss"] = True
    return without_log_folder(ppo_class(config).load(path, env=env, device=config.device, **overrides))


def saved_n_envs(path: Path) -> int:
    """How many envs the PPO saved at `path` learnt on: a run resumes on those, whatever the
    default is now (a rollout's shape, the normalisers' running returns and the saved rollout
    size per env all assume them)."""
    data, _, _ = load_from_zip_file(path, load_data=True, device="cpu")
    return int(data["n_envs"])


def without_log_folder(model: PPO) -> PPO:
    """Give `model` a logger with no outputs.

    Left alone, SB3 makes a logger at every `learn()` and with it an empty SB3-<timestamp>
    folder in the temp directory: a trainer that runs for weeks would leave thousands. The
    run's metrics go to the database instead (trainer.store.log_metrics).
    """
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model
