"""The run's settings as a package both sides stand on: it loads nothing of either."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from run_settings.run import ENV_REWARD, LEARNED_REWARD, RunConfig

ROOT = Path(__file__).resolve().parents[2]


def test_the_settings_load_nothing_of_the_web_app_the_trainer_or_their_heavy_libraries() -> None:
    """The web app and the trainer both import run_settings; an import of either from it would
    tie them in a circle, and torch, MuJoCo or gymnasium would load into every web process."""
    script = (
        "import sys\n"
        "import run_settings.run\n"
        "project = {'app', 'trainer', 'research', 'benchmarks'}\n"
        "heavy = {'torch', 'mujoco', 'gymnasium', 'stable_baselines3', 'av'}\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & (project | heavy)))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_a_run_learns_from_the_learned_reward_unless_it_names_the_envs() -> None:
    base = dict(env_id="Hopper-v5", env_kwargs={}, feedback_kind="preference", n_classes=None, segment_steps=50,
                total_steps=1000)  # fmt: skip
    assert RunConfig(**base).reward_source == LEARNED_REWARD  # type: ignore[arg-type]
    assert RunConfig(**base, reward_source=ENV_REWARD).reward_source == "env"  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="reward_source must be one of"):
        RunConfig(**base, reward_source="oracle")  # type: ignore[arg-type]
