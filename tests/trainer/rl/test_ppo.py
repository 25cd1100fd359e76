"""PPO as the trainer builds it: no log folders left behind."""

from __future__ import annotations

import tempfile
from pathlib import Path

import gymnasium as gym
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from trainer.config import PPOConfig
from trainer.rl.ppo import load_ppo, make_ppo


@pytest.fixture
def temp_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The temp directory SB3's default logger would write into."""
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    return temp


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
