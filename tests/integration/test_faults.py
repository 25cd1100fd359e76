"""Faults on real processes: `kill -9` of the web server and of a trainer worker, a restart in
the middle of a timed condition, and a locked or unreachable database.

The server and workers are real subprocesses (tests/integration/processes.py) killed with
SIGKILL; the participant is a scripted rater talking HTTP on loopback, with client-generated
label ids that it retries, unchanged, after a connection error, as the participant page does.
"""

from __future__ import annotations

import json
import logging
import socket
import sqlite3
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.experiments.records import assign, create_participant, create_run
from app.main import create_app
from app.models import (
    Assignment,
    Checkpoint,
    Experiment,
    Label,
    Metric,
    Participant,
    Run,
    RunStatus,
    WorkerHeartbeat,
    utcnow,
)
from app.participants.capacity import MISSED_BEATS
from app.settings import Settings
from research.participant_client import (
    LabelResult,
    ParticipantApiError,
    ParticipantClient,
    RequestStopped,
    Stage,
    new_client_id,
)
from tests.conftest import CLASSES, EAGER_PPO, SMALL_CLIPS, Study, add_rating_queries, free_port, make_study
from tests.integration.processes import (
    Process,
    RestartableServer,
    cmdline,
    descendants,
    is_running,
    start_server,
    start_worker,
    wait_for,
)

# --- a scripted rater that survives server restarts ----------------------------------------------


@dataclass
class Rater:
    """Labels as fast as it can through the participant client: next, then a label under a fresh
    client id; on a lost connection or a 503 the client repeats the same request (the same label
    id and answer) until it gets an answer or the deadline passes. A refused label, undo or next
    is recorded as unexpected."""

    base_url: str
    token: str
    n_labels: int
    deadline: float
    stop: threading.Event = field(default_factory=threading.Event)
    undo_at: int | None = None  # undo the label with this index (0-based) right after giving it
    skip_at: int | None = None  # send a skip as this label
    sent: dict[str, dict] = field(default_factory=dict)  # label id -> {"query_id", "rating" | "skip"}, in order sent
    acked: dict[str, int] = field(default_factory=dict)  # label id -> status of the 2xx that answered it
    undone: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    posting: threading.Event = field(default_factory=threading.Event)  # set while a label POST is out
    transport_errors: int = 0
    error: BaseException | None = None

    def run(self) -> None:
        participant = ParticipantClient(
            f"{self.base_url}/p/{self.token}", timeout_s=10, backoff_s=(0.05,), retry_until=self.deadline,
            stop=self.stop,
        )
        try:
            self._run(participant)
        except RequestStopped:
            pass
        except ParticipantApiError as exc:
            self.unexpected.append(str(exc))
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc
        finally:
            self.transport_errors = participant.stats.transport_errors
            participant.close()

    def _run(self, participant: ParticipantClient) -> None:
        while len(self.acked) < self.n_labels and not self.stop.is_set():
            query = participant.next()
            self.transport_errors = participant.stats.transport_errors
            if query is None:
                time.sleep(0.1)
                continue
            i = len(self.acked)
            label_id = new_client_id()
            answer = None if i == self.skip_at else i % len(CLASSES)
            self.sent[label_id] = {"query_id": query.query_id, **({"skip": True} if answer is None else {"rating": answer})}
            self.posting.set()
            try:
                result = participant.label(query, answer, client_id=label_id)
            finally:
                self.posting.clear()
            if not result.stored:
                self.unexpected.append(f"label {label_id}: refused, {result.code}")
                return
            self.acked[label_id] = 201 if result.created else 200
            if i == self.undo_at:
                if not participant.undo(label_id).undone:
                    self.unexpected.append(f"undo {label_id}: not undone")
                    return
                self.undone.append(label_id)


def start_rater(rater: Rater) -> threading.Thread:
    thread = threading.Thread(target=rater.run, name="rater", daemon=True)
    thread.start()
    return thread


def check_rater(rater: Rater, thread: threading.Thread, timeout_s: float) -> None:
    thread.join(timeout=timeout_s)
    assert not thread.is_alive(), "the rater did not finish in time"
    assert rater.error is None, repr(rater.error)
    assert not rater.unexpected, rater.unexpected


def labels_of(session_factory: sessionmaker[Session], token: str) -> list[Label]:
    with session_factory() as session:
        participant = session.scalars(select(Participant).where(Participant.token == token)).one()
        return list(session.scalars(select(Label).where(Label.participant_id == participant.id).order_by(Label.id)))


# --- 1. kill -9 of the web server while labels are being posted ---------------------------------

N_LABELS = 120
KILL_AFTER = (30, 75)  # acknowledged labels before each kill


@pytest.mark.slow
def test_every_acknowledged_label_survives_kill9_of_the_server_exactly_once(
    settings: Settings, session_factory: sessionmaker[Session], real_segment, real_clip, tmp_path: Path
) -> None:
    study = make_study(
        session_factory, condition=RatingCondition(n_classes=len(CLASSES), class_labels=tuple(CLASSES)),
        segment=real_segment, clip=real_clip, n_queries=N_LABELS + 5,
    )
    with RestartableServer(database_url=settings.database_url, data_dir=settings.data_dir,
                           port=free_port(), log_dir=tmp_path) as web:
        server = web.start()
        rater = Rater(server.base_url, study.token, N_LABELS, deadline=time.monotonic() + 240)
        thread = start_rater(rater)
        for kill_after in KILL_AFTER:
            wait_for(lambda k=kill_after: len(rater.acked) >= k or rater.error or rater.unexpected,
                     timeout_s=120, interval_s=0.01, what=f"{kill_after} labels acknowledged")
            assert rater.error is None and not rater.unexpected, (rater.error, rater.unexpected)
            # Kill while a label is on its way (before, during or after the server handles it).
            rater.posting.wait(timeout=10)
            server.kill9()
            time.sleep(0.5)  # the rater meets a dead server for a while
            server = web.start()
        check_rater(rater, thread, timeout_s=240)

    # The kills really hit the rater: it saw broken connections and retried through them.
    assert rater.transport_errors >= len(KILL_AFTER), rater.transport_errors
    assert len(rater.acked) == N_LABELS == len(rater.sent)
    replays = sum(1 for status in rater.acked.values() if status == 200)
    print(f"transport errors {rater.transport_errors}, labels stored before a kill and acknowledged "
          f"on retry as replays: {replays}")

    labels = labels_of(session_factory, study.token)
    stored = Counter(label.client_id for label in labels)
    assert [cid for cid, n in stored.items() if n > 1] == [], "a label was stored twice"
    missing = set(rater.acked) - set(stored)
    assert not missing, f"{len(missing)} acknowledged labels are not in the database"
    assert set(stored) <= set(rater.sent), "the database holds labels nobody sent"
    # Every label sent was retried until acknowledged, so stored == acknowledged, one each.
    assert len(labels) == len(set(rater.acked))
    # ...with the answer that was sent (a retry after the restart did not change it), and no
    # query answered twice.
    for label in labels:
        assert label.query_id == rater.sent[label.client_id]["query_id"]
        assert label.rating == rater.sent[label.client_id]["rating"]
    assert len({label.query_id for label in labels}) == len(labels)
    with session_factory() as session:
        # What the participant is told (labels_given) matches what is stored.
        assert session.scalar(select(func.count(Label.id)).where(Label.run_id == study.run_id)) == N_LABELS


@pytest.mark.slow
def test_a_label_stored_as_the_server_dies_is_acknowledged_once_on_retry(
    settings: Settings, session_factory: sessionmaker[Session], study: Study, tmp_path: Path
) -> None:
    """The worst moment for a kill: the label is committed but its answer never reaches the
    participant. The page retries the same id on the restarted server: 200, the stored label,
    nothing stored twice; the same id with another answer is refused."""
    api = f"/api/participant/{study.token}"
    with RestartableServer(database_url=settings.database_url, data_dir=settings.data_dir,
                           port=free_port(), log_dir=tmp_path) as web:
        server = web.start()
        with ParticipantClient(f"{server.base_url}/p/{study.token}", timeout_s=20) as participant:
            query = participant.next()
        assert query is not None
        body = {"id": new_client_id(), "query_id": query.query_id, "rating": 3}
        payload = json.dumps(body).encode()
        # Send the POST and never read its answer, as if the connection broke on the way back.
        with socket.create_connection(("127.0.0.1", server.port), timeout=20) as raw:
            raw.sendall(
                f"POST {api}/labels HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nContent-Type: application/json\r\n"
                f"Content-Length: {len(payload)}\r\n\r\n".encode() + payload
            )
            wait_for(lambda: [lb for lb in labels_of(session_factory, study.token) if lb.client_id == body["id"]],
                     timeout_s=30, interval_s=0.02, what="the label to be committed")
            server.kill9()
        server = web.start()
        with ParticipantClient(f"{server.base_url}/p/{study.token}", timeout_s=20) as participant:
            retry = participant.label(query, 3, client_id=body["id"])
            assert retry.stored and not retry.created, retry  # a replay (200): the stored label, nothing new
            assert retry.labels_given == 1
            changed = participant.label(query, 0, client_id=body["id"])
            assert not changed.stored and changed.code == "label_id_reused", changed
            # The participant goes on with the next query.
            nxt = participant.next()
            assert nxt is not None and nxt.query_id != query.query_id and nxt.labels_given == 1
    labels = labels_of(session_factory, study.token)
    assert [(label.client_id, label.rating) for label in labels] == [(body["id"], 3)]


# --- 2. kill -9 of a trainer worker mid-run; another worker resumes it ------------------------------

N_STEPS = 512
TOTAL_STEPS = 8 * 1024
# Far longer than a rollout plus a retrain, even on a loaded 2-core host: a live worker renews its
# lease between rollouts only, and at 12 s a second worker polling beside it took its run when one
# rollout ran long under load. A dead worker's run is not waited for by its lease but taken over
# once its heartbeat has stopped for MISSED_BEATS beats (app.runs.service), which this test waits for.
LEASE_S = 300.0
# Dead after MISSED_BEATS * BEAT_S = 12 s without a beat (the default beat, 5 s, waits 30 s):
# far past the few seconds a loaded host has delayed a live worker's beats.
BEAT_S = 2.0
KILL_AT_CHECKPOINT = 2  # kill the first worker right after it wrote this many checkpoints
MAX_TRAINER_LABELS = 60


def make_trainer_experiment(session_factory: sessionmaker[Session], *, held: bool = False) -> tuple[int, str]:
    """An open-flow experiment with one run and its participant. `held`: the run is paused, so no
    worker takes it until `release_run` queues it."""
    condition = RatingCondition(n_classes=len(CLASSES), class_labels=tuple(CLASSES))
    with session_factory() as session:
        experiment = Experiment(
            name="faults", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions([condition]),
            flow="open", segment_seconds=1.5, total_steps=TOTAL_STEPS, queue_size=4, retrain_every=2,
            trainer_config={
                # One env: at the default 8 the run ends before the rater's labels have made the
                # checkpoints this kill waits for.
                "ppo": {"n_steps": N_STEPS, "batch_size": 128, "n_epochs": 2, "n_envs": 1, **EAGER_PPO},
                "reward": {"epochs": 5},
                "retrain_idle_s": 0.5,
                "lease_s": LEASE_S,
                "render": SMALL_CLIPS,
            },
        )
        session.add(experiment)
        session.flush()
        run = create_run(session, experiment=experiment, condition=condition)
        participant = create_participant(session, experiment=experiment)
        assign(session, participant=participant, run=run, position=0, started_at=utcnow())
        if held:
            run.status = RunStatus.paused.value
        session.commit()
        return run.id, participant.token


def release_run(session_factory: sessionmaker[Session], run_id: int) -> None:
    with session_factory() as session:
        session.execute(sa.update(Run).where(Run.id == run_id).values(status=RunStatus.queued.value))
        session.commit()


@dataclass
class RunSample:
    at: datetime
    status: str
    worker_id: str | None
    env_steps: int
    lease_expires_at: datetime | None
    checkpoints: int


def heartbeat_of(session_factory: sessionmaker[Session], worker_id: str) -> datetime | None:
    """When this worker's heartbeat was last seen, or None: it has not beaten yet."""
    with session_factory() as session:
        return session.scalar(select(WorkerHeartbeat.seen_at).where(WorkerHeartbeat.worker_id == worker_id))


def sample_run(session_factory: sessionmaker[Session], run_id: int) -> RunSample:
    with session_factory() as session:
        run = session.get(Run, run_id)
        assert run is not None
        n = session.scalar(select(func.count(Checkpoint.id)).where(Checkpoint.run_id == run_id)) or 0
        return RunSample(utcnow(), run.status, run.worker_id, run.env_steps, run.lease_expires_at, n)


@pytest.mark.slow
def test_a_killed_workers_run_is_resumed_by_another_from_its_checkpoint(
    settings: Settings, session_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    run_id, token = make_trainer_experiment(session_factory, held=True)
    url, data_dir = settings.database_url, settings.data_dir
    samples: list[RunSample] = []

    def sample() -> RunSample:
        samples.append(sample_run(session_factory, run_id))
        return samples[-1]

    procs: list[Process] = []
    try:
        server = start_server(database_url=url, data_dir=data_dir, port=free_port(), log_path=tmp_path / "server.log")
        procs.append(server)
        # Both workers start, and both poll, before the run can be taken: which of them takes it is
        # a race (`first`), and the other waits beside it (`second`), however slowly each started.
        workers = {
            worker_id: start_worker(database_url=url, data_dir=data_dir, worker_id=worker_id,
                                    log_path=tmp_path / f"{worker_id}.log", heartbeat_s=BEAT_S)
            for worker_id in ("w1", "w2")
        }  # fmt: skip
        procs += workers.values()
        wait_for(lambda: all(heartbeat_of(session_factory, w) for w in workers), timeout_s=300,
                 what="both workers to poll (their heartbeats start after their imports)")  # fmt: skip
        release_run(session_factory, run_id)
        rater = Rater(server.base_url, token, MAX_TRAINER_LABELS, deadline=time.monotonic() + 600,
                      undo_at=3, skip_at=5)
        thread = start_rater(rater)
        holder = wait_for(lambda: sample().worker_id, timeout_s=120, what="a worker to claim the run")
        other = next(w for w in workers if w != holder)
        first, second = workers[holder], workers[other]

        def ready_to_kill() -> bool:
            s = sample()
            # The second worker must not take the run of a live one.
            assert s.worker_id == holder, f"{other} took the run from a live {holder}: {s}\n{first.output()}"
            assert first.alive(), first.output()
            return s.checkpoints >= KILL_AT_CHECKPOINT

        wait_for(ready_to_kill, timeout_s=420, interval_s=0.05, what=f"{KILL_AT_CHECKPOINT} checkpoints from {holder}")
        first.kill9()
        killed = sample()
        last_beat = heartbeat_of(session_factory, holder)  # none comes after the kill
        assert last_beat is not None
        dead_at = last_beat + timedelta(seconds=MISSED_BEATS * BEAT_S)  # when readers take it for dead
        with session_factory() as session:
            resume_from = session.scalars(
                select(Checkpoint).where(Checkpoint.run_id == run_id).order_by(Checkpoint.version.desc()).limit(1)
            ).one()
            first_steps = list(session.scalars(
                select(Metric.value).where(Metric.run_id == run_id, Metric.name == "env_steps").order_by(Metric.id)
            ))
        assert killed.status == "running" and killed.lease_expires_at is not None
        max_before = killed.env_steps
        assert resume_from.env_steps > 0

        # The second takes the run over once the first's heartbeat has stopped for MISSED_BEATS beats:
        # waited for with a deadline far past that (a loaded host), not timed.
        wait_for(lambda: sample().worker_id == other, timeout_s=MISSED_BEATS * BEAT_S + 240, interval_s=0.05,
                 what=f"{other} to take the dead worker's run over")  # fmt: skip
        claimed_at = next(s.at for s in samples if s.worker_id == other)
        # Not before the first counted as dead (each sample is read after the claim it shows, so this
        # holds however late it came), and by its heartbeat, not at its lease's end.
        assert claimed_at > dead_at, (claimed_at, dead_at)
        assert claimed_at < killed.lease_expires_at, (claimed_at, killed.lease_expires_at)
        print(f"{holder} killed at {killed.env_steps} of {TOTAL_STEPS} steps; {other} took the run over "
              f"{(claimed_at - dead_at).total_seconds():.1f} s after {holder} counted as dead")

        # Label until the run is close to its end, so that no label can arrive after its final retrain.
        def near_the_end() -> bool:
            s = sample()
            return s.status != "running" or s.env_steps >= TOTAL_STEPS - 3 * N_STEPS or not thread.is_alive()

        wait_for(near_the_end, timeout_s=300, interval_s=0.2, what="the run to near its end")
        rater.stop.set()
        check_rater(rater, thread, timeout_s=30)
        assert second.wait(timeout_s=240) == 0, second.output()
        sample()
    finally:
        for proc in procs:
            proc.cleanup()

    with session_factory() as session:
        run = session.get(Run, run_id)
        assert run is not None
        assert run.status == "done", (run.status, run.error, second.output())
        assert run.worker_id == other and run.env_steps >= TOTAL_STEPS
        checkpoints = list(session.scalars(
            select(Checkpoint).where(Checkpoint.run_id == run_id).order_by(Checkpoint.version)
        ))
        steps = list(session.scalars(
            select(Metric.value).where(Metric.run_id == run_id, Metric.name == "env_steps").order_by(Metric.id)
        ))
        labels = list(session.scalars(select(Label).where(Label.run_id == run_id).order_by(Label.id)))

    # Every checkpoint version once, in order: the second went on from the first's numbering, it did not start over.
    assert [c.version for c in checkpoints] == list(range(1, len(checkpoints) + 1))
    assert len(checkpoints) > resume_from.version

    # The step count goes back at most to the checkpoint the run resumed from: never further
    # back than the steps since the first worker's last checkpoint (one checkpoint interval).
    since_checkpoint = max_before - resume_from.env_steps
    after = steps[len(first_steps):]
    assert after, f"{other} logged no progress"
    assert min(after) >= resume_from.env_steps, (resume_from.env_steps, after[:3])
    assert max_before - min(after) <= since_checkpoint
    after_samples = [s.env_steps for s in samples if s.at >= claimed_at]
    assert min(after_samples) >= resume_from.env_steps
    for series in (first_steps, after):  # each worker's own count only goes forward
        assert series == sorted(series)

    # No label lost, none trained on twice: the final reward model saw exactly the trainable labels.
    given = set(rater.acked)
    assert given == {label.client_id for label in labels}
    undone = set(rater.undone)
    skipped = {cid for cid, body in rater.sent.items() if body.get("skip")}
    assert undone and skipped
    trainable = sorted(label.id for label in labels if label.client_id not in undone | skipped)
    final = checkpoints[-1]
    assert sorted(final.label_ids) == trainable, (final.label_ids, trainable)
    assert final.n_labels == len(trainable)
    for checkpoint in checkpoints:
        assert len(set(checkpoint.label_ids)) == len(checkpoint.label_ids)
    # The second trained on labels given after the kill, as well as the ones the first had seen
    # that still count (one undone after the first had trained on it is dropped, as it should be).
    undone_ids = {label.id for label in labels if label.client_id in undone}
    assert set(resume_from.label_ids) - undone_ids < set(final.label_ids)


ORPHAN_GRACE_S = 60.0


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_a_worker_killed_while_its_clip_process_starts_leaves_no_orphan(
    settings: Settings, session_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    """A worker killed with SIGKILL must not leave its clip-rendering child behind, holding a
    database connection and a GL context forever, even when it dies while the child is still
    starting up (importing, opening its renderer)."""
    run_id, _token = make_trainer_experiment(session_factory)
    worker = start_worker(database_url=settings.database_url, data_dir=settings.data_dir, worker_id="w1",
                          log_path=tmp_path / "w1.log")
    try:
        wait_for(lambda: sample_run(session_factory, run_id).worker_id == "w1", timeout_s=120,
                 what="the worker to claim the run")
        # The clip process is a multiprocessing "spawn" child of the worker: kill as it appears.
        clip_processes = wait_for(
            lambda: [pid for pid in descendants(worker.pid) if "multiprocessing.spawn" in cmdline(pid)],
            timeout_s=120, interval_s=0.05, what="the clip process to start",
        )
        children = descendants(worker.pid)
        assert all(is_running(pid) for pid in clip_processes)
        worker.kill9()
        deadline = time.monotonic() + ORPHAN_GRACE_S
        while time.monotonic() < deadline and any(is_running(pid) for pid in children):
            time.sleep(0.2)
        left = {pid: cmdline(pid)[:120] for pid in children if is_running(pid)}
        assert not left, f"processes of the killed worker still run {ORPHAN_GRACE_S:.0f} s later: {left}"
    finally:
        worker.cleanup()


# --- 3. a restart in the middle of a participant's timed condition -------------------------------

CONDITION_MINUTES = 10.0


def make_timed_participant(session_factory: sessionmaker[Session], real_segment, real_clip) -> tuple[str, int]:
    """consent, samples, condition (rating, 10 minutes), questionnaire, condition (preference), ..."""
    conditions = [RatingCondition(n_classes=len(CLASSES), class_labels=tuple(CLASSES)), PreferenceCondition()]
    with session_factory() as session:
        experiment = Experiment(
            name="timed", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions(conditions),
            flow="study", practice_queries=0, condition_minutes=CONDITION_MINUTES, break_minutes=0,
            questionnaire_after_condition="nasa-tlx", questionnaire_final=None,
        )
        session.add(experiment)
        session.flush()
        participant = create_participant(session, experiment=experiment)
        runs = []
        for position, condition in enumerate(conditions):
            run = create_run(session, experiment=experiment, condition=condition)
            assign(session, participant=participant, run=run, position=position)
            runs.append(run)
        add_rating_queries(session, run_id=runs[0].id, segment=real_segment, clip=real_clip, n=6)
        session.commit()
        return participant.token, runs[0].id


def timed_stage(participant: ParticipantClient) -> tuple[Stage, float, float, datetime, datetime]:
    """The stage, and the monotonic and wall-clock times just before and just after asking."""
    t0, w0 = time.monotonic(), datetime.now(UTC)
    stage = participant.stage()
    return stage, t0, time.monotonic(), w0, datetime.now(UTC)


def post_label(participant: ParticipantClient, rating: int) -> LabelResult:
    query = participant.next()
    assert query is not None and query.practice is False, query
    return participant.label(query, rating)


@pytest.mark.slow
def test_a_timed_condition_goes_on_after_a_server_kill_with_the_right_timer(
    settings: Settings, session_factory: sessionmaker[Session], real_segment, real_clip, tmp_path: Path
) -> None:
    token, run_id = make_timed_participant(session_factory, real_segment, real_clip)
    with RestartableServer(database_url=settings.database_url, data_dir=settings.data_dir,
                           port=free_port(), log_dir=tmp_path) as web:
        server = web.start()
        with ParticipantClient(f"{server.base_url}/p/{token}", timeout_s=20, backoff_s=()) as participant:
            assert participant.http.get(f"{server.base_url}/p/{token}").status_code == 200
            assert participant.start().kind == "consent"
            assert participant.consent(0).kind == "samples"
            s = participant.advance(1)
            assert (s.kind, s.index, s.condition_kind) == ("condition", 2, "rating")
            assert post_label(participant, 1).stored
            before, b0, b1, _, _ = timed_stage(participant)

        server.kill9()
        time.sleep(3.0)  # the participant waits on a dead server
        server = web.start()

        with ParticipantClient(f"{server.base_url}/p/{token}", timeout_s=20, backoff_s=()) as participant:
            after, a0, a1, wall0, wall1 = timed_stage(participant)
            # Same stage, same stored start and end; one label given so far.
            for key in ("index", "kind", "position", "started_at", "ends_at", "condition_kind", "classes", "total"):
                assert getattr(after, key) == getattr(before, key), key
            assert after.labels_given == 1
            # The timer went on while the server was down: seconds_left fell by the wall time
            # between the two requests (within the requests' own durations), not reset.
            assert before.seconds_left is not None and after.seconds_left is not None and after.ends_at
            fell = before.seconds_left - after.seconds_left
            assert (a0 - b1) - 0.25 <= fell <= (a1 - b0) + 0.25, (fell, a0 - b1, a1 - b0)
            assert fell >= 3.0
            ends_at = datetime.fromisoformat(after.ends_at)
            assert (ends_at - wall1).total_seconds() - 0.25 <= after.seconds_left \
                <= (ends_at - wall0).total_seconds() + 0.25

            # A reload of the page does not restart the timer either.
            assert participant.http.get(f"{server.base_url}/p/{token}").status_code == 200
            assert participant.stage().ends_at == before.ends_at

            # Labels still post, and count; the condition is still running.
            r = post_label(participant, 2)
            assert r.stored and r.labels_given == 2, r
            with pytest.raises(ParticipantApiError) as running:
                participant.advance(2)
            assert (running.value.status, running.value.code) == (409, "condition_running")

            # The restarted server ends the condition at the stored end time: move it to just ahead.
            with session_factory() as session:
                participant_row = session.scalars(select(Participant).where(Participant.token == token)).one()
                assignment = session.scalars(
                    select(Assignment).where(Assignment.participant_id == participant_row.id, Assignment.position == 0)
                ).one()
                assert assignment.started_at is not None and assignment.ends_at is not None
                assert assignment.ends_at == ends_at
                assert assignment.ends_at - assignment.started_at == timedelta(minutes=CONDITION_MINUTES)
                assignment.ends_at = utcnow() + timedelta(seconds=1.5)
                session.commit()
            time.sleep(2.0)
            with pytest.raises(ParticipantApiError) as time_up:
                participant.next()
            assert (time_up.value.status, time_up.value.code) == (409, "time_up")
            assert participant.advance(2).kind == "questionnaire"

    with session_factory() as session:
        labels = list(session.scalars(select(Label).where(Label.run_id == run_id)))
    assert len(labels) == 2 and not any(label.practice for label in labels)


# --- 4. the database locked or unavailable: 503 with Retry-After, never a 500 ------------------------


def assert_clear_503(r: httpx.Response) -> None:
    assert r.status_code == 503, (r.status_code, r.text[:500])
    assert r.headers["content-type"].startswith("application/json")
    assert int(r.headers["retry-after"]) >= 1
    detail = r.json()["detail"]
    assert isinstance(detail, str) and detail
    assert "Traceback" not in r.text and "sqlalchemy" not in r.text.lower() and "psycopg" not in r.text.lower()


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_a_locked_sqlite_database_gives_503_and_retry_after_then_the_retry_succeeds(
    settings: Settings, session_factory: sessionmaker[Session], study: Study, caplog: pytest.LogCaptureFixture
) -> None:
    app = create_app(settings.model_copy(update={"sqlite_busy_timeout_ms": 200}))
    path = make_url(settings.database_url).database
    assert path
    with TestClient(app, raise_server_exceptions=False) as client:
        api = f"/api/participant/{study.token}"
        # No repeats by the client: the test sees the 503 itself, then repeats as a client would.
        participant = ParticipantClient(f"/p/{study.token}", http=client, backoff_s=())
        query = participant.next()
        assert query is not None
        label_id = new_client_id()

        locker = sqlite3.connect(path, isolation_level=None, timeout=0)
        try:
            locker.execute("BEGIN EXCLUSIVE")
            started = time.monotonic()
            with caplog.at_level(logging.WARNING, logger="app.main"), pytest.raises(ParticipantApiError) as busy:
                participant.label(query, 2, client_id=label_id)
            assert busy.value.code == "database_unavailable"
            assert_clear_503(busy.value.response)
            assert time.monotonic() - started < 5, "the short busy timeout was not applied"
            # The operator's log says why.
            assert f"database error on POST {api}/labels: database is locked" in caplog.text
            # Reads go on in WAL mode: the participant still sees where they are.
            assert participant.stage().kind == "condition"
            assert locker.execute("SELECT count(*) FROM label").fetchone() == (0,)
        finally:
            locker.execute("ROLLBACK")
            locker.close()

        retry = participant.label(query, 2, client_id=label_id)
        assert retry.stored and retry.created, retry
        again = participant.label(query, 2, client_id=label_id)
        assert again.stored and not again.created  # a second retry stores nothing
    app.state.engine.dispose()
    with session_factory() as session:
        assert [label.client_id for label in session.scalars(select(Label))] == [label_id]


def test_an_unreachable_postgresql_server_gives_503_not_500() -> None:
    url = f"postgresql+psycopg://postgres@127.0.0.1:{free_port()}/nowhere"
    app = create_app(Settings(database_url=url))
    with TestClient(app, raise_server_exceptions=False) as client:
        body = {"id": uuid.uuid4().hex, "query_id": 1, "rating": 0}
        for method, path, kwargs in [
            ("GET", "/api/participant/some-token/stage", {}),
            ("GET", "/api/participant/some-token/next", {}),
            ("POST", "/api/participant/some-token/labels", {"json": body}),
            ("GET", "/api/participant/some-token/clips/1-AAAAAAAAAAAAAAAAAAAAAA.mp4", {}),
            # With a session cookie to check, the researcher API needs the database too.
            ("GET", "/api/researcher/experiments", {"headers": {"cookie": "rbrl_session=e30.bm9wZQ"}}),
        ]:
            started = time.monotonic()
            assert_clear_503(client.request(method, path, **kwargs))
            assert time.monotonic() - started < 10
        # Without a cookie there is nothing to look up: a plain 401, database or not.
        assert client.get("/api/researcher/experiments").status_code == 401
    app.state.engine.dispose()


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["postgresql"], indirect=True)
def test_a_locked_postgresql_table_gives_503_not_a_request_that_hangs(
    settings: Settings, session_factory: sessionmaker[Session], study: Study
) -> None:
    """The PostgreSQL twin of SQLite's busy timeout: a write blocked by another transaction's
    lock gives up after a bounded time with 503, instead of hanging for as long as the lock is held."""
    hold_s, answer_within_s = 25.0, 15.0
    app = create_app(settings)
    locker = sa.create_engine(settings.database_url)
    with TestClient(app, raise_server_exceptions=False) as client:
        participant = ParticipantClient(f"/p/{study.token}", http=client, backoff_s=())
        query = participant.next()
        assert query is not None
        label_id = new_client_id()
        connection = locker.connect()
        transaction = connection.begin()
        # Blocks writes to the queries (as a long trainer transaction or a migration would), not reads.
        connection.execute(sa.text("LOCK TABLE query IN EXCLUSIVE MODE"))
        release = threading.Timer(hold_s, transaction.rollback)
        release.start()
        try:
            started = time.monotonic()
            with pytest.raises(ParticipantApiError) as busy:
                participant.label(query, 2, client_id=label_id)
            took = time.monotonic() - started
        finally:
            release.cancel()
            if transaction.is_active:
                transaction.rollback()
            connection.close()
        assert took < answer_within_s, f"the request hung {took:.1f} s behind the lock (answered {busy.value.status})"
        assert busy.value.code == "database_unavailable"
        assert_clear_503(busy.value.response)
        retry = participant.label(query, 2, client_id=label_id)
        assert retry.stored and retry.created
    app.state.engine.dispose()
    locker.dispose()
