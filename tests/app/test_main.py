"""The web app (app.main, with its command line in app.__main__ and app.cli) stands without the
trainer: the settings both share live in run_settings, below both."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_web_app_serves_and_checks_trainer_settings_with_the_trainer_absent(tmp_path: Path) -> None:
    """In a fresh process (other tests' imports would hide one) where `import trainer` fails."""
    script = (
        "import sys\n"
        "sys.modules['trainer'] = None  # any import of the trainer is now an ImportError\n"
        "import app.__main__, app.cli\n"
        "from app.experiments.trainer_settings import check_trainer_config\n"
        "from app.main import create_app\n"
        "from app.settings import Settings\n"
        f"create_app(Settings(database_url='sqlite:///{tmp_path}/rbrl.db', data_dir={str(tmp_path)!r}))\n"
        "settings = {'ppo': {'learning_rate': 0.0001}, 'reward': {'epochs': 5}, 'render': {'width': 128}, 'seed': 3}\n"
        "for env_id in ('HalfCheetah-v5', 'dm_control/walker-walk-v0'):\n"
        "    assert check_trainer_config(settings, env_id=env_id) == settings\n"
        "print('served and checked')\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "served and checked"


def test_no_module_of_the_web_app_imports_the_trainer() -> None:
    """Also the imports deferred into functions, which importing the modules does not run."""
    found = []
    for path in sorted((ROOT / "app").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
            )
            trainer = [name for name in names if name.split(".")[0] == "trainer"]
            found += [f"{path.relative_to(ROOT)}:{node.lineno} {name}" for name in trainer]
    assert found == []
