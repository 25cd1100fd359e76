"""`python -m trainer`: a worker that claims queued runs from the database and trains them."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path

from app.db import make_engine, make_session_factory
from app.settings import get_settings


def main(argv: list[str] | None = None) -> int:
    settings = get_settings()
    parser = argparse.ArgumentParser(prog="python -m trainer", description=__doc__)
    parser.add_argument("--database-url", default=settings.database_url)
    parser.add_argument("--data-dir", type=Path, default=settings.data_dir)
    parser.add_argument("--max-runs", type=int, default=None, help="exit after this many runs have ended")
    parser.add_argument("--poll", type=float, default=2.0, help="seconds between looks for a queued run")
    parser.add_argument("--worker-id", default=None)
    parser.add_argument("--heartbeat", type=float, default=5.0,
                        help="seconds between the worker's signs of life (dead after 6 missed)")
    args = parser.parse_args(argv)

    logging.basicConfig(level=logging.INFO, format="%(asctime)s trainer %(levelname)s %(message)s")
    stop = threading.Event()

    def _request_stop(signum: int, _frame: object) -> None:
        logging.getLogger(__name__).info("signal %d: stopping after this rollout", signum)
        stop.set()

    # Before the slow imports (torch, MuJoCo), so a Ctrl-C while starting stops cleanly too.
    signal.signal(signal.SIGINT, _request_stop)
    signal.signal(signal.SIGTERM, _request_stop)
    from trainer.checkpoints import CheckpointOptions
    from trainer.rl.envs import route_mujoco_warnings
    from trainer.worker import work

    route_mujoco_warnings()

    engine = make_engine(args.database_url, sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    work(
        session_factory=make_session_factory(engine),
        data_dir=args.data_dir,
        stop=stop,
        worker_id=args.worker_id,
        poll_s=args.poll,
        max_runs=args.max_runs,
        heartbeat_s=args.heartbeat,
        checkpoint_options=CheckpointOptions(store=settings.checkpoint_store, keep=settings.checkpoint_keep),
    )
    engine.dispose()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
