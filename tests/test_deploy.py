"""docker-compose.yml, checked by a real compose tool (Debian's docker-compose; no engine needed)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent


def compose_config(*files: str) -> dict:
    tool = shutil.which("docker-compose")
    if tool is None:
        pytest.fail("docker-compose is not installed: `make test` installs Debian's docker-compose")
    args = [tool]
    for name in files:
        args += ["-f", str(ROOT / name)]
    result = subprocess.run([*args, "config"], capture_output=True, text=True, cwd=ROOT, env={"PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    return yaml.safe_load(result.stdout)


def test_compose_file_is_valid_and_has_the_services() -> None:
    config = compose_config("docker-compose.yml")
    assert set(config["services"]) == {"postgres", "migrate", "web", "trainer"}
    assert set(config["volumes"]) == {"postgres-data", "rbrl-data"}
    web, trainer, migrate = (config["services"][n] for n in ("web", "trainer", "migrate"))
    for service in (web, trainer, migrate):
        assert service["environment"]["DATABASE_URL"].startswith("postgresql+psycopg://")
    # Migrations run once, before the app and the workers start.
    assert web["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert trainer["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert migrate["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert migrate["command"] == ["python", "-m", "app", "migrate"]
    # `--scale trainer=N` needs a service without a fixed name or host port.
    assert "container_name" not in trainer and "ports" not in trainer
    assert trainer["command"] == ["python", "-m", "trainer"]


def test_gpu_override_gives_trainers_an_nvidia_device() -> None:
    trainer = compose_config("docker-compose.yml", "docker-compose.gpu.yml")["services"]["trainer"]
    (device,) = trainer["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and "gpu" in device["capabilities"]
    assert trainer["environment"]["MUJOCO_GL"] == "egl"
