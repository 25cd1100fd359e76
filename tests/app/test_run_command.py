"""`python -m app run` (what `make run` starts): demo, URLs, and a clean stop on Ctrl-C."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.conftest import free_port

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]


def _ignore_sigint() -> None:
    """As a shell starts a background job: SIGINT ignored (inherited through exec)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize(
    ("how", "stop"),
    [("ctrl-c", lambda pid: os.killpg(pid, signal.SIGINT)), ("kill", lambda pid: os.kill(pid, signal.SIGTERM))],
    ids=["ctrl-c", "kill"],
)
def test_run_starts_the_demo_and_ctrl_c_or_kill_stops_every_process(tmp_path: Path, backend: str, how, stop) -> None:  # type: ignore[no-untyped-def]
    port = free_port()
    env = {**os.environ, "DATABASE_URL": f"sqlite:///{tmp_path}/rbrl.db", "DATA_DIR": str(tmp_path / "data"),
           "PORT": str(port), "MUJOCO_GL": "egl", "RESEARCHER_PASSWORD": "test-only"}
    # Its own process group, as a terminal gives it: Ctrl-C signals the whole group.
    # Started with SIGINT ignored, as from a script's background job: Ctrl-C must work anyway.
    process = subprocess.Popen([sys.executable, "-m", "app", "run", "--workers", "2"], cwd=ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
                               preexec_fn=_ignore_sigint)
    lines: list[str] = []
    children: list[str] = []
    try:
        deadline = time.monotonic() + 120
        assert process.stdout is not None
        while time.monotonic() < deadline and not any("participant:" in line for line in lines):
            lines.append(process.stdout.readline())
        participant = re.search(r"participant: (\S+)", "".join(lines))
        assert participant, "".join(lines)
        assert f"researcher:  http://127.0.0.1:{port}/" in "".join(lines)
        page = None
        while time.monotonic() < deadline:
            try:
                page = httpx.get(participant.group(1), timeout=5)
                break
            except httpx.HTTPError:
                time.sleep(0.5)
        assert page is not None and page.status_code == 200
        assert "very good" in page.text  # the demo's 4 classes
        children = subprocess.run(["pgrep", "-P", str(process.pid)], capture_output=True, text=True).stdout.split()
        assert len(children) == 3  # the web app and two trainers
    finally:
        stop(process.pid)
        try:
            output, _ = process.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)  # never leave a demo running past a failed test
            for pid in children:
                subprocess.run(["kill", "-9", pid], check=False)
            raise
    assert process.returncode == 0, output
    assert "Traceback" not in output, output
    left = [pid for pid in children if Path(f"/proc/{pid}").exists()]
    assert left == [], "processes were left running"
