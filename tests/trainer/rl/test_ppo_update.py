"""PPO's update with the compiled loss: SB3's update, to the bit eagerly and to float rounding
compiled, and it survives a machine that cannot compile and a save and load."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from run_settings.sections import PPOConfig
from trainer.rl import ppo_update
from trainer.rl.ppo import load_ppo, make_ppo, policy_kwargs, ppo_class, without_log_folder
from trainer.rl.ppo_update import CompiledLossPPO

pytestmark = pytest.mark.slow  # every test here runs PPO updates on a real env

SETTINGS: dict[str, Any] = {"n_steps": 64, "batch_size": 16, "n_epochs": 3, "learning_rate": 1e-3, "seed": 0,
                             "device": "cpu", "verbose": 0}


def learned(algorithm: type[PPO], steps: int = 128, **kwargs: Any) -> PPO:
    """`algorithm` on Pendulum, built and trained at once: SB3 samples actions from torch's
    global generator, which building seeds, so two models must not be built side by side."""
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    model = without_log_folder(algorithm("MlpPolicy", env, **{**SETTINGS, **kwargs}))
    model.learn(total_timesteps=steps)
    return model


def assert_same_parameters(a: PPO, b: PPO) -> None:
    for (name, x), y in zip(a.policy.state_dict().items(), b.policy.state_dict().values(), strict=True):
        assert torch.equal(x, y), name


@pytest.mark.parametrize("extra", [{}, {"clip_range_vf": 0.2}, {"target_kl": 0.002}],
                         ids=["defaults", "value clipping", "early stop on KL"])
def test_the_eager_update_is_sb3s_to_the_bit(extra: dict[str, Any]) -> None:
    sb3 = learned(PPO, **extra)
    ours = learned(CompiledLossPPO, compile_loss=False, **extra)
    assert_same_parameters(sb3, ours)
    assert ours._n_updates == sb3._n_updates
    if "target_kl" in extra:  # the early stop really cut epochs short, at the same place
        assert sb3._n_updates < 2 * SETTINGS["n_epochs"]
    logged, theirs = ours.logger.name_to_value, sb3.logger.name_to_value
    assert logged.keys() == theirs.keys()
    for key, value in theirs.items():
        assert logged[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key


def test_the_compiled_update_is_sb3s_to_float_rounding_and_really_compiled() -> None:
    sb3 = learned(PPO)
    compiled = learned(CompiledLossPPO, compile_loss=True)
    assert compiled.compile_loss and compiled._loss is not ppo_update.ppo_loss  # no fallback happened
    for x, y in zip(sb3.policy.parameters(), compiled.policy.parameters(), strict=True):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)
    assert compiled.logger.name_to_value["train/value_loss"] == pytest.approx(
        sb3.logger.name_to_value["train/value_loss"], rel=1e-4)


def test_a_machine_that_cannot_compile_trains_on_eagerly_with_a_warning(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def no_compiler(function: Any) -> Any:
        def failing(*args: Any) -> Any:
            raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found")

        return failing

    sb3 = learned(PPO)
    monkeypatch.setattr(ppo_update.torch, "compile", no_compiler)
    with caplog.at_level("WARNING", logger=ppo_update.__name__):
        fallen_back = learned(CompiledLossPPO, compile_loss=True)
    assert "torch.compile of PPO's loss failed (RuntimeError: InvalidCxxCompiler" in caplog.text
    assert fallen_back.compile_loss is False and fallen_back._loss is ppo_update.ppo_loss
    assert_same_parameters(sb3, fallen_back)  # every update, the first included, was SB3's


def test_the_config_picks_the_update_and_checkpoints_move_between_them(tmp_path: Path) -> None:
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    compiled = PPOConfig(n_steps=64, batch_size=32, n_epochs=1, n_envs=1)
    plain = PPOConfig(n_steps=64, batch_size=32, n_epochs=1, n_envs=1, compile_loss=False)
    assert PPOConfig().compile_loss is True
    assert ppo_class(compiled) is CompiledLossPPO and ppo_class(plain) is PPO
    model = make_ppo(env, compiled, seed=0)
    assert type(model) is CompiledLossPPO
    model.learn(total_timesteps=64)
    model.save(tmp_path / "compiled.zip")  # the compiled function is left out of the pickle
    # A run saved compiled resumes plain where the config says so, and the other way round
    # (runs saved before the compiled update existed are plain SB3 checkpoints).
    as_plain = load_ppo(tmp_path / "compiled.zip", env, plain)
    assert type(as_plain) is PPO
    as_plain.learn(total_timesteps=64, reset_num_timesteps=False)
    as_plain.save(tmp_path / "plain.zip")
    resumed = load_ppo(tmp_path / "plain.zip", env, compiled)
    assert type(resumed) is CompiledLossPPO and resumed.compile_loss
    resumed.learn(total_timesteps=64, reset_num_timesteps=False)
    assert resumed.num_timesteps == 192 and resumed._loss is not ppo_update.ppo_loss


def test_the_policy_settings_reach_the_compiled_update() -> None:
    """make_ppo's settings (the preset's networks, fused Adam) hold for the subclass too."""
    config = PPOConfig(n_steps=64, batch_size=32, n_epochs=1, n_envs=1, net_arch=(32, 32))
    model = make_ppo(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), config, seed=0)
    assert model.policy_kwargs == policy_kwargs(config)
    assert model.policy.optimizer.param_groups[0]["fused"] is True
