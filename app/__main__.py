"""`python -m app`: migrate, create the demo, serve, or run everything (`make run`); and the
researcher's commands (experiments, participants, runs, status, export), which app.cli runs."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time

from app import cli
from app.db import make_engine, make_session_factory
from app.experiments.demo import ensure_demo
from app.migrate import upgrade
from app.settings import Settings, get_settings

# How long Ctrl-C waits for the trainer to finish its rollout and save a checkpoint.
STOP_GRACE_S = 60.0


def migrate(settings: Settings) -> None:
    upgrade(settings.database_url)


def demo_links(settings: Settings) -> tuple[str, str]:
    """Create the demo experiment if missing; return the researcher and participant URLs."""
    engine = make_engine(settings.database_url, sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    try:
        demo = ensure_demo(make_session_factory(engine)())
        return f"{settings.base_url}/", f"{settings.base_url}/p/{demo.participant.token}"
    finally:
        engine.dispose()


def serve_command(settings: Settings) -> list[str]:
    # uvicorn believes X-Forwarded-For/-Proto from 127.0.0.1 unless told otherwise, which lets any
    # local client pose as any address; it believes exactly TRUSTED_PROXIES here (none by default).
    proxies = ["--forwarded-allow-ips", ",".join(settings.trusted_proxies)] if settings.trusted_proxies else [
        "--no-proxy-headers"
    ]
    return [
        sys.executable, "-m", "uvicorn", "--factory", "app.main:create_app",
        "--host", settings.host, "--port", str(settings.port), "--log-level", "warning", *proxies,
    ]


def run_all(settings: Settings, *, workers: int = 1) -> int:
    """Web app and `workers` trainer workers, until Ctrl-C or until any of them exits."""
    # Ctrl-C and a plain `kill` (what docker, systemd and CI send) both stop everything. Set
    # explicitly: a shell starts background jobs with SIGINT ignored, and Python keeps that.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _interrupt)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    migrate(settings)
    researcher_url, participant_url = demo_links(settings)
    # Each child in its own session: a Ctrl-C reaches only this launcher, which then asks each
    # child to stop (SIGTERM) and waits, so no child is interrupted halfway through starting.
    web = subprocess.Popen(serve_command(settings), start_new_session=True)
    trainers = [subprocess.Popen([sys.executable, "-m", "trainer"], start_new_session=True) for _ in range(workers)]
    print(
        "\nRbRL studio is running.\n"
        f"  researcher:  {researcher_url}\n"
        f"  participant: {participant_url}\n"
        f"{workers} trainer worker(s). The first clips appear within about a minute. Ctrl-C stops everything.\n"
        "On the first start the web app prints the researcher's password once (or set RESEARCHER_PASSWORD).\n",
        flush=True,
    )
    children = [web, *trainers]
    code = 0
    try:
        while all(child.poll() is None for child in children):
            time.sleep(0.5)
        code = next(child.returncode for child in children if child.returncode is not None) or 1
        print("a process exited; stopping the others", file=sys.stderr)
    except KeyboardInterrupt:
        print("\nstopping (the trainer saves a checkpoint first)...", flush=True)
    finally:
        _stop(children)
    return code


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _stop(children: list[subprocess.Popen[bytes]]) -> None:
    for child in children:
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for child in children:
        try:
            child.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in cli.COMMANDS:
        return cli.main(argv, prog="python -m app")  # one implementation of the researcher's commands
    parser = argparse.ArgumentParser(
        prog="python -m app", description=__doc__,
        epilog=f"Also: {', '.join(cli.COMMANDS)} (see `python -m app experiments --help` and app/cli.py).",
    )
    parser.add_argument("command", choices=["run", "serve", "migrate", "demo"])
    parser.add_argument("--workers", type=int, default=1, help="trainer workers for `run` (one run each at a time)")
    args = parser.parse_args(argv)
    settings = get_settings()
    if args.command == "migrate":
        migrate(settings)
    elif args.command == "demo":
        migrate(settings)
        researcher_url, participant_url = demo_links(settings)
        print(f"researcher:  {researcher_url}\nparticipant: {participant_url}")
    elif args.command == "serve":
        migrate(settings)
        os.execv(sys.executable, serve_command(settings))
    else:
        if args.workers < 1:
            parser.error("--workers must be at least 1")
        return run_all(settings, workers=args.workers)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
