"""A paid crowd study end to end, as a researcher runs it (issue #27's "Done when"): the real web
server and ONE `python -m trainer` worker; an experiment with a 3-class rating and a preference
condition (short timed conditions, a practice query, repeats and attention checks on), an
enrolment link for Prolific with a cap; beside it an archived experiment with runs the worker
must never take. Prolific-style arrivals come through the link, one declines consent, the
others label whatever clips they get until the end. What the researcher depends on is checked:
nobody is stranded (each ends on the page and code they should get), the worker is not lost to
the archived experiment, and sessions.csv / labels.csv say whom to pay and hold what was sent.
SQLite only: the PostgreSQL side of each part has its own tests."""

from __future__ import annotations

import csv
import io
import re
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.enrolment import service as enrolment
from app.experiments.records import create_run
from app.experiments.service import get_experiment, set_archived
from app.export import tables
from app.models import Checkpoint, Experiment, Participant, Run, utcnow
from app.settings import Settings
from research.participant_client import Answer, ParticipantApiError, ParticipantClient, ServedQuery, Stage
from tests.conftest import EAGER_PPO, SMALL_CLIPS, free_port
from tests.integration.processes import start_server, start_worker

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]

CLASSES = ("bad", "okay", "good")
CONDITION_MINUTES = 0.5  # 30 s per condition: the whole study in a few minutes
COMPLETION, DECLINED, FULL = "C0MPL3TE", "NOCONSENT", "FULL0001"
COMPLETE_URL = "https://app.prolific.com/submissions/complete?cc={code}"
STUDY_ID = "60aa11bb22cc33dd44ee55ff"
# Prolific's ids are 24 hex characters; one takes part, one declines.
FINISHERS = ["5f1e2d3c4b5a69788796a5b4"]
DECLINER = "0123456789abcdef01234567"
STUDY_DEADLINE_S = 900  # generous: the one worker starts each run afresh, on a loaded machine
WATCH_S = 1.5  # a clip's length: a rater who answers at once drains the queue and pauses the clock


def _experiments(session_factory: sessionmaker[Session]) -> tuple[int, int, dict[int, str]]:
    """The live study and, beside it, an archived one whose runs nobody wants any more. Returns
    the study's id, the link's slug and the archived runs with the status they have after archiving."""
    trainer_config = {"ppo": {"n_steps": 256, "batch_size": 64, "n_epochs": 1, "n_envs": 1, **EAGER_PPO}, "lease_s": 10.0,
                      "render": SMALL_CLIPS}
    with session_factory() as session:
        study = Experiment(
            name="crowd study", env_id="HalfCheetah-v5", env_kwargs={}, flow="study",
            conditions=dump_conditions([RatingCondition(n_classes=3, class_labels=CLASSES), PreferenceCondition()]),
            practice_queries=1, condition_minutes=CONDITION_MINUTES, break_minutes=0,
            questionnaire_after_condition="", questionnaire_final="",  # None would take the column defaults
            segment_seconds=1.5, total_steps=1_000_000, queue_size=2, retrain_every=5,
            repeat_share=0.3, attention_share=0.2,  # both switched on, as in the study tried in #27
            trainer_config=trainer_config,
        )  # fmt: skip
        old = Experiment(
            name="old study", env_id="HalfCheetah-v5", env_kwargs={}, flow="open",
            conditions=dump_conditions([RatingCondition(n_classes=3, class_labels=CLASSES)]),
            segment_seconds=1.5, total_steps=4_000_000, trainer_config=trainer_config,
        )  # fmt: skip
        session.add_all([study, old])
        session.flush()
        create_run(session, experiment=old, condition=RatingCondition(n_classes=3, class_labels=CLASSES))
        session.commit()
        link = enrolment.open_link(session, experiment=study, now=utcnow(), data=enrolment.parse_link({
            "cap": 2, "platform": "prolific", "parameters": "PROLIFIC_PID, STUDY_ID, SESSION_ID",
            "completion_url": COMPLETE_URL, "completion_code": COMPLETION, "declined_code": DECLINED,
            "full_code": FULL, "max_wait_minutes": 60,  # a loaded machine must not turn anyone away
        }))  # fmt: skip
        slug, study_id = link.slug, study.id
        # Archiving pauses the queued run; a run queued after archiving stays queued: neither may be claimed.
        set_archived(session, experiment=get_experiment(session, old.id), archived=True)
        create_run(session, experiment=get_experiment(session, old.id), condition=PreferenceCondition())
        session.commit()
        archived = {r.id: r.status for r in session.scalars(select(Run).where(Run.experiment_id == old.id))}
    assert sorted(archived.values()) == ["paused", "queued"]
    return study_id, slug, archived


def _arrive(base_url: str, slug: str, pid: str) -> httpx.Response:
    params = {"PROLIFIC_PID": pid, "STUDY_ID": STUDY_ID, "SESSION_ID": f"session-{pid[:6]}"}
    return httpx.get(f"{base_url}/join/{slug}", params=params, follow_redirects=False, timeout=60)


def _answer(query: ServedQuery, i: int) -> Answer:
    """The scripted rater's i-th answer: every class, and first/second/equal, in turn."""
    return i % len(CLASSES) if query.kind == "rating" else (0, 1, 0.5)[i % 3]


def _take_part(client: ParticipantClient) -> dict[str, tuple[int, Answer]]:
    """Through the whole study as its page goes: consent, samples, then for each condition its
    practice query and the timed condition, answering every query served, to the last page.
    Returns each stored label's client id -> (query id, answer)."""
    sent: dict[str, tuple[int, Answer]] = {}
    deadline = time.monotonic() + STUDY_DEADLINE_S
    stage = client.start()
    stage = client.consent(stage.index)
    while stage.kind != "thanks":
        assert time.monotonic() < deadline, f"stuck at {stage}"
        if stage.kind not in ("practice", "condition"):
            stage = client.advance(stage.index)  # the samples page
            continue
        stage = _label_stage(client, stage, sent, deadline)
    return sent


def _label_stage(client: ParticipantClient, stage: Stage, sent: dict[str, tuple[int, Answer]], deadline: float) -> Stage:
    """Label a practice round or a timed condition until it is over, then move on. The wait for
    clips (a worker on another run) is waited out: the condition's clock stands still meanwhile."""
    while time.monotonic() < deadline:
        try:
            query = client.next()
        except ParticipantApiError as exc:  # the practice done or the time up since the last look
            assert exc.code in ("practice_finished", "time_up"), exc
            query = None
        if query is not None:
            time.sleep(WATCH_S)  # watching the clip; the condition's clock runs meanwhile
            result = client.label(query, answer := _answer(query, len(sent)))
            if result.stored:
                assert result.client_id is not None
                sent[result.client_id] = (query.query_id, answer)
        now = client.stage()
        over = now.practice_left == 0 if now.kind == "practice" else (now.seconds_left or 0) <= 0
        if now.index != stage.index:
            return now
        if over:
            try:
                return client.advance(stage.index)
            except ParticipantApiError as exc:
                assert exc.code == "condition_running", exc  # the clock's rounding: a moment more
        if query is None:
            time.sleep(min(client.retry_after_s, 1.0))
    raise AssertionError(f"{stage.kind} {stage.position} did not end in time ({client.waiting})")


def _csv(session_factory: sessionmaker[Session], experiment_id: int, table: str) -> list[dict[str, str]]:
    with session_factory() as session:
        text = b"".join(tables.iter_csv(session, experiment_id=experiment_id, table=table)).decode()
    return list(csv.DictReader(io.StringIO(text)))


def test_a_paid_crowd_study_ends_everyone_on_their_code_and_exports_whom_to_pay(
    settings: Settings, session_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    url, data_dir = settings.database_url, settings.data_dir
    study_id, slug, archived = _experiments(session_factory)
    server = start_server(database_url=url, data_dir=data_dir, port=free_port(), log_path=tmp_path / "server.log")
    worker = start_worker(database_url=url, data_dir=data_dir, worker_id="w1", max_runs=None, heartbeat_s=1.0,
                          log_path=tmp_path / "w1.log")  # fmt: skip
    clients: dict[str, ParticipantClient] = {}
    try:
        # Everyone arrives through the link (the cap of 2 is then full: a third is refused).
        for pid in [*FINISHERS, DECLINER]:
            arrival = _arrive(server.base_url, slug, pid)
            assert arrival.status_code == 303 and arrival.headers["location"].startswith("/p/"), arrival.text
            clients[pid] = ParticipantClient(server.base_url + arrival.headers["location"], timeout_s=60)
        full = _arrive(server.base_url, slug, "fedcba9876543210fedcba98")
        assert full.status_code == 409 and "This study is full" in full.text

        # The decliner opens the page and declines at consent (the page's form post).
        decliner = clients[DECLINER]
        assert decliner.start().kind == "consent"
        declined = httpx.post(f"{server.base_url}/p/{decliner.token}/decline", data={"from_stage": "0"},
                              follow_redirects=False, timeout=60)  # fmt: skip
        assert declined.status_code == 303, declined.text

        # The other takes part to the end (a thread each, as several would share the one worker).
        with ThreadPoolExecutor(len(FINISHERS)) as pool:
            sent = dict(zip(FINISHERS, pool.map(_take_part, [clients[p] for p in FINISHERS])))
        assert worker.alive(), worker.output()
        for pid in FINISHERS:
            assert any(label[1] is not None for label in sent[pid].values()), f"{pid} labelled nothing"

        # The archived experiment's runs were never claimed: not trained, no checkpoint, no worker.
        with session_factory() as session:
            for run_id, status in archived.items():
                run = session.get(Run, run_id)
                assert run is not None
                assert (run.status, run.env_steps, run.worker_id, run.started_at) == (status, 0, None, None), run_id
                assert session.scalars(select(Checkpoint).where(Checkpoint.run_id == run_id)).first() is None
        assert not any(f"run {run_id}" in worker.output(tail=10**7) for run_id in archived), worker.output()

        # Nobody is stranded: each page shows its code and sends them back to Prolific.
        for pid, (kind, code) in {**{p: ("completion", COMPLETION) for p in FINISHERS},
                                  DECLINER: ("declined", DECLINED)}.items():  # fmt: skip
            page = httpx.get(f"{server.base_url}/p/{clients[pid].token}", timeout=60).text
            redirect = COMPLETE_URL.format(code=code)
            assert f'content="{enrolment.REDIRECT_S};url={redirect}"' in page, (pid, page[-3000:])
            if kind == "completion":
                assert re.search(rf'id="completion-code"[^>]*>{code}<', page), page[-3000:]
                assert clients[pid].stage().kind == "thanks"
            else:
                assert "You chose not to take part" in page and code in page

        # sessions.csv: one row per arrival, with what they were shown and when: whom to pay.
        sessions = {row["external_id"]: row for row in _csv(session_factory, study_id, "sessions")}
        assert sorted(sessions) == sorted([*FINISHERS, DECLINER])
        for pid, row in sessions.items():
            assert row["url_PROLIFIC_PID"] == pid and row["url_STUDY_ID"] == STUDY_ID
            assert row["session_ids"] == f"session-{pid[:6]}" and row["arrived_at"] and not row["turned_away_at"]
            if pid == DECLINER:
                assert (row["code_kind"], row["code_shown"]) == ("declined", DECLINED)
                assert row["declined_at"] and not row["finished_at"]
            else:
                assert (row["code_kind"], row["code_shown"]) == ("completion", COMPLETION)
                assert row["finished_at"] and not row["declined_at"]
                assert row["condition_1_ended_early"] == row["condition_2_ended_early"] == ""  # ran their time

        # labels.csv: each label carries the platform id, and the labels are those the clients sent.
        with session_factory() as session:
            codes = {p.external_id: p.code for p in session.scalars(
                select(Participant).where(Participant.experiment_id == study_id))}  # fmt: skip
        labels = _csv(session_factory, study_id, "labels")
        for pid in FINISHERS:
            rows = {row["client_id"]: row for row in labels if row["external_id"] == pid}
            assert all(row["participant_code"] == codes[pid] for row in rows.values())
            assert sorted(rows) == sorted(sent[pid])
            for client_id, (query_id, answer) in sent[pid].items():
                row = rows[client_id]
                given = row["rating"] if row["query_kind"] == "rating" else row["preference"]
                assert (int(row["query_id"]), float(given), row["undone_at"]) == (query_id, answer, ""), row
        assert {row["external_id"] for row in labels} == set(FINISHERS)  # the decliner labelled nothing
    finally:
        for client in clients.values():
            client.close()
        worker.cleanup()
        server.cleanup()
