"""The sections of a run's settings: PPO's presets, and each section's own checks."""

from __future__ import annotations

import pytest

from app.environments import is_dm_control
from run_settings.sections import (
    PPO_PRESETS,
    PPOConfig,
    RenderConfig,
    RewardModelConfig,
    default_ppo_preset,
    ppo_config,
)


def test_each_benchmark_env_gets_its_zoo_preset_and_overrides_win() -> None:
    cheetah = ppo_config("HalfCheetah-v5")
    assert (cheetah.n_steps, cheetah.batch_size, cheetah.n_epochs, cheetah.gamma) == (512, 64, 20, 0.98)
    assert cheetah.net_arch == (256, 256) and cheetah.activation == "relu" and cheetah.normalize_observations
    assert default_ppo_preset("Hopper-v5") == "zoo-hopper" and default_ppo_preset("Ant-v5") == "zoo-mujoco"
    assert ppo_config("HalfCheetah-v5", {"preset": "sb3"}) == PPOConfig()
    assert ppo_config("HalfCheetah-v5", {"n_envs": 4}).n_envs == 4
    with pytest.raises(ValueError, match="unknown PPO preset 'fast'"):
        ppo_config("HalfCheetah-v5", {"preset": "fast"})
    with pytest.raises(ValueError, match="divide n_steps"):
        ppo_config("HalfCheetah-v5", {"n_envs": 3})
    assert set(PPO_PRESETS) >= {"sb3", "zoo-halfcheetah", "zoo-hopper", "zoo-walker2d"}


@pytest.mark.parametrize(
    "env_id",
    ["dm_control/walker-walk-v0", "dm_control/quadruped-walk-v0", "HalfCheetah-v5", "Walker2d-v5", "Ant-v5",
     "other/walker-walk-v0"],
)  # fmt: skip
def test_deepmind_controls_tasks_and_only_they_take_bprefs_preset(env_id: str) -> None:
    """The preset table names DeepMind Control by its ids' namespace; app.environments decides
    what a DeepMind Control id is for the rest of the product, and the two agree."""
    assert (default_ppo_preset(env_id) == "bpref-dmc") == is_dm_control(env_id)


def test_an_unknown_clip_schedule_is_refused() -> None:
    with pytest.raises(ValueError, match="clip_schedule must be one of"):
        PPOConfig(clip_schedule="cosine")


@pytest.mark.parametrize(
    ("field", "value"), [("lr", float("nan")), ("lr", 0.0), ("epochs", 2**70), ("n_members", 10**9), ("k", float("inf"))]
)
def test_reward_settings_out_of_bounds_are_refused(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"^{field} must be"):
        RewardModelConfig(**{field: value})


def test_render_config_rejects_odd_sizes() -> None:
    with pytest.raises(ValueError):
        RenderConfig(width=255)
    with pytest.raises(ValueError):
        RenderConfig(shadow_size=-1)
    with pytest.raises(ValueError, match="width must be a whole number from 16 to 2,048"):
        RenderConfig(width=10**9)
    with pytest.raises(ValueError, match="max_fps must be a finite number above 0"):
        RenderConfig(max_fps=float("inf"))
