"""Real web-server and trainer-worker processes for the fault tests: start them, wait until
they are ready, kill them with SIGKILL, and clean up whatever they leave behind.

Each process starts in its own session (process group), so that the children it spawns
(the trainer's clip process, multiprocessing's resource tracker) can be found and reaped
after the leader has been killed: `kill9()` kills the leader only, as a crash or the OOM
killer would; `cleanup()` kills the whole group, for the test's teardown.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]
RESEARCHER_PASSWORD = "fault tests only, not a secret"


def _env(database_url: str, data_dir: Path, extra: dict[str, str] | None) -> dict[str, str]:
    env = {
        **os.environ,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "DATABASE_URL": database_url,
        "DATA_DIR": str(data_dir),
        "RESEARCHER_PASSWORD": RESEARCHER_PASSWORD,
        "PYTHONUNBUFFERED": "1",
    }
    env.update(extra or {})
    return env


def process_state(pid: int) -> str | None:
    """The kernel's one-letter state of a process ('R', 'S', 'Z', ...), or None if it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    return stat.rsplit(")", 1)[1].split()[0]


def is_running(pid: int) -> bool:
    """Alive and not a zombie (a zombie has exited; only its exit status is left)."""
    state = process_state(pid)
    return state is not None and state not in ("Z", "X")


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def descendants(pid: int) -> list[int]:
    """Every live process below `pid`, found through /proc (children, grandchildren, ...)."""
    parents: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        parents.setdefault(int(fields[1]), []).append(int(entry.name))
    found: list[int] = []
    todo = [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return [p for p in found if is_running(p)]


class Process:
    """One child process (leader of its own process group), with its output in a log file."""

    def __init__(self, name: str, command: list[str], env: dict[str, str], log_path: Path) -> None:
        self.name = name
        self.command = command
        self.log_path = log_path
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, "ab")  # noqa: SIM115 - closed in cleanup()
        self.popen = subprocess.Popen(
            command, cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True
        )
        self.pid = self.popen.pid
        self.pgid = self.pid

    def output(self, tail: int = 6000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-tail:]
        except FileNotFoundError:
            return ""

    def alive(self) -> bool:
        return self.popen.poll() is None

    def kill9(self, timeout_s: float = 30.0) -> None:
        """SIGKILL the process itself (not its children), and reap it."""
        os.kill(self.pid, signal.SIGKILL)
        self.popen.wait(timeout=timeout_s)

    def wait(self, timeout_s: float) -> int:
        return self.popen.wait(timeout=timeout_s)

    def cleanup(self) -> None:
        """Kill the process and everything left in its process group; idempotent."""
        if self.popen.poll() is None:
            os.kill(self.pid, signal.SIGKILL)
            try:
                self.popen.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(self.pgid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if not self._log.closed:
            self._log.close()


class Server(Process):
    """`uvicorn --factory app.main:create_app` on a loopback port."""

    def __init__(self, *, database_url: str, data_dir: Path, port: int, log_path: Path,
                 env: dict[str, str] | None = None) -> None:
        self.port = port
        self.base_url = f"http://127.0.0.1:{port}"
        command = [
            sys.executable, "-m", "uvicorn", "--factory", "app.main:create_app",
            "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
        ]
        super().__init__(f"server:{port}", command, _env(database_url, data_dir, env), log_path)

    def wait_ready(self, timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.alive():
                raise RuntimeError(f"{self.name} exited with {self.popen.returncode}:\n{self.output()}")
            try:
                if httpx.get(f"{self.base_url}/openapi.json", timeout=5).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"{self.name} did not start within {timeout_s} s:\n{self.output()}")


def start_server(*, database_url: str, data_dir: Path, port: int, log_path: Path,
                 env: dict[str, str] | None = None, timeout_s: float = 90.0) -> Server:
    server = Server(database_url=database_url, data_dir=data_dir, port=port, log_path=log_path, env=env)
    try:
        server.wait_ready(timeout_s)
    except BaseException:
        server.cleanup()
        raise
    return server


class RestartableServer:
    """The web app on one fixed port, which a test may kill and start again; on exit every
    server it started is cleaned up. Each start logs to its own file in ``log_dir``."""

    def __init__(self, *, database_url: str, data_dir: Path, port: int, log_dir: Path) -> None:
        self.database_url, self.data_dir, self.port, self.log_dir = database_url, data_dir, port, log_dir
        self.servers: list[Server] = []

    def start(self) -> Server:
        self.servers.append(start_server(database_url=self.database_url, data_dir=self.data_dir, port=self.port,
                                         log_path=self.log_dir / f"server-{len(self.servers)}.log"))
        return self.servers[-1]

    def __enter__(self) -> RestartableServer:
        return self

    def __exit__(self, *_exc: object) -> None:
        for server in self.servers:
            server.cleanup()


def start_worker(*, database_url: str, data_dir: Path, worker_id: str, log_path: Path,
                 max_runs: int | None = 1, poll_s: float = 0.2, heartbeat_s: float = 5.0) -> Process:
    """`python -m trainer` with its own worker id."""
    command = [
        sys.executable, "-m", "trainer", "--database-url", database_url, "--data-dir", str(data_dir),
        "--worker-id", worker_id, "--poll", str(poll_s), "--heartbeat", str(heartbeat_s),
    ]
    if max_runs is not None:
        command += ["--max-runs", str(max_runs)]
    return Process(f"worker:{worker_id}", command, _env(database_url, data_dir, None), log_path)


def wait_for(predicate, *, timeout_s: float, interval_s: float = 0.1, what: str = "condition"):  # type: ignore[no-untyped-def]
    """Poll `predicate` until it returns something truthy (returned), or fail after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)
