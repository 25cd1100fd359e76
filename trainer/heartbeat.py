"""The worker's heartbeat: one row per worker (app.models.WorkerHeartbeat), refreshed by a thread.

A thread rather than the feedback loop: between rollouts can be minutes apart on a busy
host, and a worker waiting for a run has no loop at all. A beat that fails (the database is
briefly away) is only logged: the next one tries again, and readers see the worker as dead
after app.participants.capacity.MISSED_BEATS missed beats.

Each beat also renews the lease of the run the worker trains: a rollout and its PPO update can
outlast the lease on a loaded host (a walker rollout under BPref's preset took minutes at a load
of 15 on 2 cores), and a lease renewed only between rollouts then lapses while the worker is
alive, so the run is queued again and taken from it. A worker that stops beating (killed, a
paused VM, the database out of reach) still loses its run as before.
"""

from __future__ import annotations

import logging
import threading
from datetime import datetime, timedelta

from sqlalchemy import update
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.db import session_scope
from app.models import Run, RunStatus, WorkerHeartbeat, utcnow

log = logging.getLogger(__name__)


def beat(
    session: Session, *, worker_id: str, run_id: int | None, beat_s: float, lease_s: float | None = None,
    now: datetime | None = None,
) -> None:
    """Record that this worker is alive now and trains `run_id` (None: it polls); with `lease_s`,
    extend its lease on that run, if the run is still its own and running."""
    now = now or utcnow()
    if run_id is not None and lease_s is not None:
        session.execute(
            update(Run)
            .where(Run.id == run_id, Run.worker_id == worker_id, Run.status == RunStatus.running.value)
            .values(lease_expires_at=now + timedelta(seconds=lease_s))
            .execution_options(synchronize_session=False)
        )
    result = session.execute(
        update(WorkerHeartbeat)
        .where(WorkerHeartbeat.worker_id == worker_id)
        .values(run_id=run_id, beat_s=beat_s, seen_at=now, stopped_at=None)
    )
    if result.rowcount == 0:
        session.add(WorkerHeartbeat(worker_id=worker_id, run_id=run_id, beat_s=beat_s, started_at=now, seen_at=now))
    session.commit()


def stopped(session: Session, *, worker_id: str, now: datetime | None = None) -> None:
    """A clean stop: the worker is gone at once, not after missed beats."""
    now = now or utcnow()
    session.execute(
        update(WorkerHeartbeat).where(WorkerHeartbeat.worker_id == worker_id).values(run_id=None, stopped_at=now)
    )
    session.commit()


class Heartbeat:
    """Beats every `beat_s` seconds in a daemon thread until `stop()`; `run_id` is what it reports
    (and, with `lease_s`, the run whose lease each beat extends)."""

    def __init__(
        self, session_factory: sessionmaker[Session], *, worker_id: str, beat_s: float = 5.0,
        lease_s: float | None = None,
    ) -> None:
        self.session_factory = session_factory
        self.worker_id = worker_id
        self.beat_s = beat_s
        self.lease_s = lease_s
        self.run_id: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"heartbeat-{worker_id}", daemon=True)

    def start(self) -> Heartbeat:
        self.beat_now()
        self._thread.start()
        return self

    def set_run(self, run_id: int | None) -> None:
        """Report a new run (or none) at once, not at the next beat."""
        self.run_id = run_id
        self.beat_now()

    def beat_now(self) -> None:
        try:
            with session_scope(self.session_factory) as session:
                beat(session, worker_id=self.worker_id, run_id=self.run_id, beat_s=self.beat_s, lease_s=self.lease_s)
        except OperationalError as error:  # busy or away: readers will see missed beats
            # Expected now and then (a writer held SQLite's lock past the busy timeout on a loaded
            # host): one line, not a traceback, which would bury the log.
            log.warning("worker %s: heartbeat missed: %s", self.worker_id, error.orig)
        except Exception:
            log.warning("worker %s: heartbeat failed", self.worker_id, exc_info=True)

    def _loop(self) -> None:
        while not self._stop.wait(self.beat_s):
            self.beat_now()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=self.beat_s + 5)
        try:
            with session_scope(self.session_factory) as session:
                stopped(session, worker_id=self.worker_id)
        except Exception:
            log.warning("worker %s: could not record the stop", self.worker_id, exc_info=True)
