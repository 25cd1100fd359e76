"""docker-compose.yml, checked by a real compose tool (Debian's docker-compose; no engine needed),
and the Caddyfile its HTTPS proxy runs."""

from __future__ import annotations

import ipaddress
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from app.__main__ import serve_command
from app.settings import Settings

pytestmark = pytest.mark.slow  # every test here runs a compose tool in a subprocess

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
    assert set(config["services"]) == {"postgres", "migrate", "web", "trainer", "proxy"}
    assert set(config["volumes"]) == {"postgres-data", "rbrl-data", "caddy-data", "caddy-config"}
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


def _published(service: dict) -> set[int]:
    return {int(port["published"]) for port in service.get("ports", [])}


def test_only_the_https_proxy_is_published_and_the_app_believes_only_it() -> None:
    config = compose_config("docker-compose.yml")
    services = config["services"]
    web, proxy = services["web"], services["proxy"]
    # Nothing but the proxy is reachable from outside: no plain HTTP on 8000 for the cookie to go in clear.
    assert {name for name, service in services.items() if service.get("ports")} == {"proxy"}
    assert _published(proxy) == {80, 443}
    assert proxy["image"].startswith("caddy:")
    mounts = {volume["target"] if isinstance(volume, dict) else volume.split(":")[1] for volume in proxy["volumes"]}
    assert {"/etc/caddy/Caddyfile", "/data"} <= mounts  # its config, and its certificates kept
    # The web app trusts X-Forwarded-* from the proxy's fixed address, and that address only.
    proxy_ip = proxy["networks"]["default"]["ipv4_address"]
    (subnet,) = (ipaddress.ip_network(c["subnet"]) for c in config["networks"]["default"]["ipam"]["config"])
    assert ipaddress.ip_address(proxy_ip) in subnet
    env = web["environment"]
    assert env["TRUSTED_PROXIES"] == proxy_ip
    assert env["COOKIE_SECURE"] == "true" and env["PUBLIC_URL"].startswith("https://")
    # ... and the command that starts it is the one that hands that list to uvicorn.
    assert web["command"] == ["python", "-m", "app", "serve"]
    settings = Settings(**{key.lower(): value for key, value in env.items() if key in ("TRUSTED_PROXIES", "HOST", "PORT")})
    command = serve_command(settings)
    assert command[command.index("--forwarded-allow-ips") + 1] == proxy_ip
    assert command[command.index("--host") + 1] == "0.0.0.0"


def test_serve_command_believes_no_forwarded_headers_by_default() -> None:
    command = serve_command(Settings(_env_file=None))
    assert "--no-proxy-headers" in command and "--forwarded-allow-ips" not in command
    command = serve_command(Settings(trusted_proxies="10.0.0.5, 10.1.0.0/16"))  # type: ignore[arg-type]
    assert command[command.index("--forwarded-allow-ips") + 1] == "10.0.0.5,10.1.0.0/16"


def test_a_proxy_list_that_is_not_addresses_is_refused() -> None:
    with pytest.raises(ValueError, match="TRUSTED_PROXIES: 'proxy' is not an IP address"):
        Settings(trusted_proxies="proxy")  # type: ignore[arg-type]


def test_caddyfile_serves_https_with_hsts_to_the_web_service() -> None:
    text = (ROOT / "Caddyfile").read_text()
    code = "\n".join(line.split("#", 1)[0] for line in text.splitlines())  # without comments
    assert re.search(r"Strict-Transport-Security\s+\"max-age=(\d+)", code)
    assert int(re.search(r"max-age=(\d+)", code).group(1)) >= 180 * 24 * 3600  # type: ignore[union-attr]
    assert re.search(r"reverse_proxy\s+web:8000", code)
    assert "http://" not in code  # a site address without a scheme: Caddy serves it over HTTPS
    assert "trusted_proxies" not in code  # Caddy then replaces any X-Forwarded-For a client sends
    caddy = shutil.which("caddy")
    if caddy:  # where Caddy is installed, it checks the file itself
        result = subprocess.run([caddy, "validate", "--config", str(ROOT / "Caddyfile"), "--adapter", "caddyfile"],
                                capture_output=True, text=True)  # fmt: skip
        assert result.returncode == 0, result.stderr
