"""Capacity on real processes: participants arriving together with fewer trainer workers than
runs wait in line (told their place and wait) with their clocks standing still, the next worker
takes the next in line, and a worker killed mid-condition leaves its participant waiting, their
clock paused. The web server and `python -m trainer` processes, on SQLite and on PostgreSQL (the
rules themselves are tested in tests/app/participants/test_capacity.py and test_admission.py)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition, dump_conditions
from app.experiments.records import assign, create_participant, create_run
from app.models import Assignment, Experiment, Participant, utcnow
from app.participants import capacity
from app.settings import Settings
from research.participant_client import ParticipantClient
from tests.conftest import CLASSES, EAGER_PPO, SMALL_CLIPS, free_port
from tests.integration.processes import start_server, start_worker, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite", "postgresql"], indirect=True)]

MINUTES = 3
BEAT_S = 0.5


def _study(session_factory: sessionmaker[Session], n: int) -> tuple[list[str], list[int]]:
    """A one-condition study (consent, samples, a timed rating condition); `n` participants, each
    with a run of their own. Returns their tokens and runs, in arrival order."""
    condition = RatingCondition(n_classes=len(CLASSES), class_labels=tuple(CLASSES))
    with session_factory() as session:
        experiment = Experiment(
            name="capacity", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions([condition]),
            flow="study", practice_queries=0, condition_minutes=MINUTES, break_minutes=0,
            questionnaire_after_condition=None, questionnaire_final=None,
            segment_seconds=1.5, total_steps=1_000_000, queue_size=2, retrain_every=50,
            trainer_config={"ppo": {"n_steps": 256, "batch_size": 64, "n_epochs": 1, **EAGER_PPO}, "lease_s": 6.0,
                            "render": SMALL_CLIPS},
        )  # fmt: skip
        session.add(experiment)
        session.flush()
        tokens, runs = [], []
        for _ in range(n):
            run = create_run(session, experiment=experiment, condition=condition)
            participant = create_participant(session, experiment=experiment)
            assign(session, participant=participant, run=run, position=0)
            tokens.append(participant.token)
            runs.append(run.id)
        session.commit()
        return tokens, runs


def _arrive(client: ParticipantClient) -> None:
    """Consent, then past the sample videos into the condition, as the study page goes."""
    stage = client.start()
    stage = client.consent(stage.index)
    while stage.kind != "condition":
        stage = client.advance(stage.index)


def _assignment(session_factory: sessionmaker[Session], token: str) -> Assignment:
    with session_factory() as session:
        return session.scalars(
            select(Assignment).join(Participant).where(Participant.token == token)
        ).one()


def test_participants_queue_for_workers_and_a_killed_worker_pauses_its_participants_clock(
    settings: Settings, session_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    url, data_dir = settings.database_url, settings.data_dir
    tokens, runs = _study(session_factory, 3)
    server = start_server(database_url=url, data_dir=data_dir, port=free_port(), log_path=tmp_path / "server.log")
    workers = []
    clients = [ParticipantClient(f"{server.base_url}/p/{t}", timeout_s=30) for t in tokens]
    try:
        workers.append(start_worker(database_url=url, data_dir=data_dir, worker_id="w1", max_runs=None,
                                    heartbeat_s=BEAT_S, log_path=tmp_path / "w1.log"))  # fmt: skip
        with ThreadPoolExecutor(3) as pool:  # three people arrive together
            list(pool.map(_arrive, clients))

        # One worker: one run is trained and its participant gets clips (who depends on whose run
        # was queued first); the others wait in line by arrival, their clocks standing still.
        def anyone_served() -> int | None:
            for i, client in enumerate(clients):
                if client.next() is not None:
                    return i + 1
            return None

        first = wait_for(anyone_served, timeout_s=240, interval_s=0.5, what=f"clips\n{workers[0].output()}") - 1
        rest = [i for i in range(3) if i != first]
        assert [clients[i].next() for i in rest] == [None, None]
        assert [(clients[i].waiting.place, clients[i].waiting.workers_alive) for i in rest] == [(1, 1), (2, 1)]
        first_wait, second_wait = (clients[i].waiting.estimated_wait_s for i in rest)
        assert 0 < first_wait <= MINUTES * 60 and second_wait == pytest.approx(first_wait + MINUTES * 60, abs=5)
        assert _assignment(session_factory, tokens[first]).paused_since is None  # admitted: its clock runs
        for i in rest:
            assert _assignment(session_factory, tokens[i]).paused_since is not None
        with session_factory() as session:
            state = capacity.capacity(session, now=utcnow())
            assert (state.alive, state.training) == (1, [runs[first]])
            assert state.warning is not None and "2 participants wait for clips" in state.warning

        # A second worker takes the next in line; the last is now first in line.
        workers.append(start_worker(database_url=url, data_dir=data_dir, worker_id="w2", max_runs=None,
                                    heartbeat_s=BEAT_S, log_path=tmp_path / "w2.log"))  # fmt: skip
        wait_for(lambda: clients[rest[0]].next(), timeout_s=240, interval_s=0.5, what=f"clips\n{workers[1].output()}")
        assert clients[rest[1]].next() is None and clients[rest[1]].waiting.place == 1

        # The first worker dies mid-condition: its participant labels what is left, then waits,
        # their clock paused; nobody trains the run (the other worker's participant labels
        # theirs now, so it does not yield).
        workers[0].kill9()
        deadline = time.monotonic() + 60
        while (query := clients[first].next()) is not None and time.monotonic() < deadline:
            assert clients[first].label(query, 1).stored
        assert query is None, "clips kept coming from a dead worker"
        assignment = _assignment(session_factory, tokens[first])
        assert assignment.paused_since is not None and assignment.pauses >= 2
        wait_for(lambda: clients[first].next() is None and clients[first].waiting.place is not None, timeout_s=10,
                 what="the dead worker's run to count as untrained")  # fmt: skip
        with session_factory() as session:
            state = capacity.capacity(session, now=utcnow())
            assert state.alive == 1 and runs[first] not in state.training
            assert assignment.participant_id in {p.participant_id for p in state.waiting}
    finally:
        for client in clients:
            client.close()
        for worker in workers:
            worker.cleanup()
        server.cleanup()
