"""PPO as the trainer builds it: no log folders left behind."""

from __future__ import annotations

import tempfile
from pathlib import Path

import gymnasium as gym
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from run_settings.sections import PPOConfig
from trainer.rl.ppo import load_ppo, make_ppo


@pytest.fixture
def temp_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The temp directory SB3's default logger would write into."""
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    return temp


@pytest.mark.slow
def test_learning_and_resuming_leave_no_log_folder(temp_dir: Path, tmp_path: Path) -> None:
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    config = PPOConfig(n_steps=64, batch_size=32, n_epochs=1)
    model = make_ppo(env, config, seed=0)
    model.learn(total_timesteps=64)
    model.save(tmp_path / "ppo.zip")
    resumed = load_ppo(tmp_path / "ppo.zip", env, config)
    resumed.learn(total_timesteps=64, reset_num_timesteps=False)
    assert resumed.num_timesteps == 128
    # (torch may make its own cache folder there; SB3 made one SB3-<timestamp> folder per learn())
    assert [p.name for p in temp_dir.iterdir() if p.name.startswith("SB3-")] == []


def test_a_preset_builds_the_networks_it_names() -> None:
    from run_settings.sections import ppo_config

    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    model = make_ppo(env, ppo_config("HalfCheetah-v5", {"n_steps": 64}), seed=0)
    linear = [m for m in model.policy.mlp_extractor.policy_net if hasattr(m, "weight")]
    assert [m.out_features for m in linear] == [256, 256]
    assert type(model.policy.mlp_extractor.policy_net[1]).__name__ == "ReLU"
    assert float(model.policy.log_std.detach()[0]) == -2.0


@pytest.mark.slow
def test_fused_adam_takes_the_same_steps_as_sb3s_own_adam() -> None:
    """The trainer's optimiser is a faster kernel of SB3's, not another optimiser: same eps,
    same parameters after learning, to float rounding."""
    import torch

    def learned(fused: bool):  # type: ignore[no-untyped-def]
        env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
        config = PPOConfig(n_steps=64, batch_size=16, n_epochs=4, n_envs=1, fused_adam=fused)
        model = make_ppo(env, config, seed=0)
        model.learn(total_timesteps=128)
        return model

    fused, own = learned(True), learned(False)
    fused_group, own_group = fused.policy.optimizer.param_groups[0], own.policy.optimizer.param_groups[0]
    assert fused_group["fused"] is True and not own_group.get("fused")
    assert fused_group["eps"] == own_group["eps"] == 1e-5
    for a, b in zip(fused.policy.parameters(), own.policy.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_every_preset_runs_its_envs_within_its_own_rollout() -> None:
    from run_settings.sections import PPO_PRESETS, ppo_config

    for preset in PPO_PRESETS:
        config = ppo_config("HalfCheetah-v5", {"preset": preset})
        # Eight envs, the worker's default; BPref's DeepMind Control setting steps its own 32.
        assert config.n_envs == (32 if preset == "bpref-dmc" else 8)
        assert config.n_steps % config.n_envs == 0
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")] * 8)
    model = make_ppo(env, ppo_config("HalfCheetah-v5"), seed=0)
    assert model.n_steps * model.n_envs == 512  # the zoo's rollout, over all envs


@pytest.mark.slow
def test_the_distribution_checks_change_no_number(torch_defaults) -> None:  # type: ignore[no-untyped-def]
    """Turning torch.distributions' argument checks off (the worker's default) is the same
    learning, bit for bit: they only check."""
    import torch

    from trainer.rl.ppo import use_torch_settings

    def learned(checks: bool):  # type: ignore[no-untyped-def]
        config = PPOConfig(n_steps=64, batch_size=16, n_epochs=4, n_envs=1, distribution_checks=checks)
        use_torch_settings(config)
        assert torch.distributions.Distribution._validate_args is checks
        model = make_ppo(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), config, seed=0)
        model.learn(total_timesteps=128)
        return model

    assert PPOConfig().distribution_checks is False
    checked, unchecked = learned(True), learned(False)
    for a, b in zip(checked.policy.parameters(), unchecked.policy.parameters(), strict=True):
        assert torch.equal(a, b)


def test_a_diverged_policy_is_an_error_that_names_the_parameter_and_the_step() -> None:
    import torch

    from trainer.rl.ppo import require_finite

    model = make_ppo(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), PPOConfig(n_steps=64, n_envs=1), seed=0)
    require_finite(model)  # a fresh policy is finite
    model.num_timesteps = 12_288
    with torch.no_grad():
        model.policy.log_std.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match=r"policy parameter log_std is not finite at 12,288 env steps"):
        require_finite(model)


@pytest.mark.slow
def test_bprefs_ppo_explores_with_state_dependent_noise_and_anneals_its_clip_range_over_the_run() -> None:
    """The paper's DeepMind Control PPO (BPref's): gSDE noise redrawn every 4 steps, 20 epochs,
    and a clip range from 0.4 at the first update to 0 at the run's last step, resumed where it
    was (SB3 calls the schedule with the share of the run still to come)."""
    from stable_baselines3.common.distributions import StateDependentNoiseDistribution

    from run_settings.sections import ppo_config

    config = ppo_config("dm_control/walker-walk-v0", {"n_steps": 64, "n_envs": 2, "n_epochs": 1})
    assert (config.use_sde, config.sde_sample_freq, config.clip_schedule) == (True, 4, "linear")
    assert ppo_config("dm_control/walker-walk-v0").n_epochs == 20
    model = make_ppo(DummyVecEnv([lambda: gym.make("Pendulum-v1")] * 2), config, seed=0)
    assert isinstance(model.policy.action_dist, StateDependentNoiseDistribution) and model.sde_sample_freq == 4
    assert [model.clip_range(left) for left in (1.0, 0.25, 0.0)] == pytest.approx([0.4, 0.1, 0.0])
    model.learn(total_timesteps=128)
    assert model.logger.name_to_value["train/clip_range"] == 0.0  # the run's last update: its steps all taken
    constant = make_ppo(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), PPOConfig(n_steps=64, n_envs=1), seed=0)
    assert constant.clip_range(0.0) == 0.2
