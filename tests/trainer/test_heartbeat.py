"""The worker's heartbeat, written while `work()` polls and trains, read as alive or dead."""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from datetime import timedelta

from sqlalchemy.orm import Session, sessionmaker

from app.db import make_engine, make_session_factory
from app.migrate import upgrade
from app.models import Run, WorkerHeartbeat, utcnow
from app.participants import capacity
from tests.conftest import Study
from trainer import store
from trainer.heartbeat import Heartbeat
from trainer.worker import work


def _row(session_factory: sessionmaker[Session], worker_id: str) -> WorkerHeartbeat | None:
    with session_factory() as session:
        return session.get(WorkerHeartbeat, worker_id)


def test_the_heartbeat_keeps_coming_reports_its_run_and_stops(session_factory: sessionmaker[Session]) -> None:
    beat = Heartbeat(session_factory, worker_id="w", beat_s=0.05).start()
    first = _row(session_factory, "w")
    assert first is not None and first.run_id is None and first.stopped_at is None
    time.sleep(0.3)
    later = _row(session_factory, "w")
    assert later is not None and later.seen_at > first.seen_at
    with session_factory() as session:
        # Alive within three beats of its last one (as of then: a loaded machine may lag here).
        assert [w.alive for w in capacity.workers(session, now=later.seen_at + timedelta(seconds=0.1))] == [True]
    beat.stop()
    with session_factory() as session:
        (state,) = capacity.workers(session, now=utcnow())
        assert not state.alive  # gone at once, not after missed beats


def test_a_worker_that_stops_beating_is_dead_after_six_missed_beats(session_factory: sessionmaker[Session]) -> None:
    """30 s at the default beat: a loaded host's late beats (15 s seen) do not make a live worker dead."""
    beat = Heartbeat(session_factory, worker_id="w", beat_s=5)
    beat.beat_now()  # never started: no more beats come, as from a killed process
    row = _row(session_factory, "w")
    assert row is not None
    assert capacity.is_alive(row, row.seen_at + timedelta(seconds=30))
    assert not capacity.is_alive(row, row.seen_at + timedelta(seconds=30.1))


def test_work_beats_while_it_polls_and_says_so_when_it_stops(session_factory: sessionmaker[Session], tmp_path) -> None:
    stop = threading.Event()
    thread = threading.Thread(
        target=work,
        kwargs=dict(session_factory=session_factory, data_dir=tmp_path, stop=stop, worker_id="poller", poll_s=0.05,
                    heartbeat_s=2.0),
    )  # fmt: skip
    thread.start()
    try:
        deadline = time.monotonic() + 20
        while (row := _row(session_factory, "poller")) is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert row is not None and row.run_id is None  # polling: no run to train
        with session_factory() as session:
            assert [(w.worker_id, w.alive) for w in capacity.workers(session, now=utcnow())] == [("poller", True)]
    finally:
        stop.set()
        thread.join(timeout=30)
    row = _row(session_factory, "poller")
    assert row is not None and row.stopped_at is not None


def test_a_beat_missed_on_a_locked_database_is_one_log_line_and_the_next_beat_lands(tmp_path, caplog) -> None:
    url = f"sqlite:///{tmp_path}/locked.db"
    upgrade(url)
    engine = make_engine(url, sqlite_busy_timeout_ms=50)
    factory = make_session_factory(engine)
    beat = Heartbeat(factory, worker_id="w", beat_s=5)
    holder = sqlite3.connect(tmp_path / "locked.db", isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")  # another writer holds the lock past the busy timeout
    with caplog.at_level(logging.WARNING, logger="trainer.heartbeat"):
        beat.beat_now()
    (record,) = caplog.records
    assert "heartbeat missed" in record.getMessage() and "locked" in record.getMessage()
    assert record.exc_info is None  # no traceback for an expected, transient miss
    assert _row(factory, "w") is None
    holder.execute("COMMIT")
    holder.close()
    beat.beat_now()
    assert _row(factory, "w") is not None
    engine.dispose()


def test_a_beating_worker_keeps_its_run_past_a_lease_its_loop_did_not_renew(
    session_factory: sessionmaker[Session], study: Study
) -> None:
    """A rollout longer than the lease (a loaded host) must not lose a live worker its run; once the
    worker stops beating, the run goes to the next worker as before."""
    with session_factory() as session:
        assert store.claim_run(session, worker_id="a", lease_s=1).id == study.run_id  # the loop's lease: 1 s
    beat = Heartbeat(session_factory, worker_id="a", beat_s=0.1, lease_s=30).start()
    beat.set_run(study.run_id)
    time.sleep(1.5)  # the loop's 1 s lease is long past; the beats have renewed it
    with session_factory() as session:
        assert store.claim_run(session, worker_id="b", lease_s=60) is None
        assert store.renew_lease(session, run_id=study.run_id, worker_id="a", lease_s=1, env_steps=10)
    beat.stop()  # a clean stop: dead at once
    with session_factory() as session:
        taken = store.claim_run(session, worker_id="b", lease_s=60)
        assert taken is not None and taken.id == study.run_id and taken.worker_id == "b"
        # A beat of the old worker that comes late extends nothing that is not its own.
        beat_row = Heartbeat(session_factory, worker_id="a", beat_s=0.1, lease_s=30)
        beat_row.run_id = study.run_id
        beat_row.beat_now()
        assert session.get(Run, study.run_id, populate_existing=True).worker_id == "b"
        assert not store.renew_lease(session, run_id=study.run_id, worker_id="a", lease_s=60, env_steps=10)
