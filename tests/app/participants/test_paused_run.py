"""A run a researcher pauses while its participant is in its condition (issue #27): once the clips
left are used the condition's clock stands still, and nothing given is lost; the participant is
told the study is paused (the API's Wait-Paused, no place in line and no estimate: a paused run
keeps no promise of a wait), and nobody else's place or estimate counts it; resumed, the clock
goes on from where it stood; stopped instead, the condition ends early, flagged `run_stopped`,
and they move on. Every test runs on SQLite and on PostgreSQL (the `backend` fixture)."""

from __future__ import annotations

import csv
import io
from datetime import datetime, timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app.errors import Conflict
from app.export import tables
from app.models import Label, Participant, RunStatus, utcnow
from app.participants import admission, capacity, flow, labelling
from app.runs import service as runs
from app.schemas import LabelIn
from app.vocabulary import EarlyEnd
from tests.app.conftest import TIMED_MINUTES, enter_condition, timed_study
from tests.conftest import add_rating_queries
from trainer import heartbeat, store

def _label_shown(session: Session, participant: Participant, now: datetime) -> None:
    """Answer the clip on screen (the page asks for it first, as it does)."""
    query = labelling.next_queries(session, participant=participant, now=now).queries[0]
    labelling.submit_label(session, participant=participant, now=now,
                           data=LabelIn(id=f"label-{query.id:06d}", query_id=query.id, rating=1))  # fmt: skip


def _labels(session: Session, participant: Participant) -> int:
    return session.query(Label).filter(Label.participant_id == participant.id).count()


def _paused_mid_condition(session: Session, real_segment, real_clip, t0: datetime):  # type: ignore[no-untyped-def]
    """`paused` labels two clips of its run, which a live worker trains; a researcher pauses the run
    after the first (its worker lets it go at its rollout end); the second is answered at t0 + 2
    minutes and then nothing is on offer. `other` waits for their own run from t0."""
    _, (paused, other) = timed_study(session, n=2)
    heartbeat.beat(session, worker_id="w1", run_id=None, beat_s=3600, now=t0)
    run_id = paused.assignments[0].run_id
    add_rating_queries(session, run_id=run_id, segment=real_segment, clip=real_clip, n=2)
    enter_condition(session, paused, t0)
    enter_condition(session, other, t0)
    claimed = store.claim_run(session, worker_id="w1", lease_s=3600, now=t0)
    assert claimed is not None and claimed.id == run_id  # the first arrival's run, in use now
    _label_shown(session, paused, t0 + timedelta(minutes=1))
    runs.pause(session, run=runs.get_run(session, run_id))
    assert store.release_run(session, run_id=run_id, worker_id="w1", env_steps=512) is RunStatus.paused
    session.expire_all()  # as the participant's next request, in a session of its own, reads it
    _label_shown(session, paused, t0 + timedelta(minutes=2))  # a clip left: still on offer, the clock ran
    assert labelling.next_queries(session, participant=paused, now=t0 + timedelta(minutes=2)).queries == []
    return paused, other


def test_a_paused_run_stands_its_condition_still_says_paused_and_goes_on_when_resumed(
    session_factory: sessionmaker[Session], client: TestClient, real_segment, real_clip
) -> None:
    t0 = utcnow() - timedelta(minutes=4)
    t2 = t0 + timedelta(minutes=2)
    with session_factory() as session:
        paused, other = _paused_mid_condition(session, real_segment, real_clip, t0)
        assignment = paused.assignments[0]
        run_id = assignment.run_id
        assert (assignment.paused_since, assignment.ended_early) == (t2, None)

        # Twenty minutes later nothing has timed out: the end moved on with the pause, both labels are kept.
        later = t0 + timedelta(minutes=22)
        result = labelling.next_queries(session, participant=paused, now=later)
        assert result.queries == [] and _labels(session, paused) == 2
        state = flow.current_state(session, participant=paused, now=later)
        assert (state.stage.kind, state.ends_at) == ("condition", later + timedelta(minutes=TIMED_MINUTES - 2))
        # They are told it is paused: no place in line, and no estimate a paused run cannot keep.
        assert result.wait is not None
        assert (result.wait.paused, result.wait.place, result.wait.estimated_wait_s, result.wait.workers_alive) == (
            True, None, None, 1
        )
        # The other participant's place and wait do not count the paused run ahead of theirs (it
        # was the first arrival's, needed now): the free worker takes theirs next, at once.
        mine = admission.wait_info(session, participant=other, run_id=other.assignments[0].run_id, since=t0, now=later)
        assert (mine.paused, mine.place, mine.estimated_wait_s) == (False, 1, 0.0)
        # The researcher is told why they wait.
        warning = capacity.capacity(session, now=later).warning
        assert warning is not None and f"1 participant waits for clips: run {run_id} paused" in warning, warning
        token = paused.token

    # The page's answer, on the clock of the request: paused, no place, no estimate.
    waiting = client.get(f"/api/participant/{token}/next")
    assert waiting.status_code == 204, waiting.text
    assert waiting.headers["Wait-Paused"] == "1"
    assert "Wait-Place" not in waiting.headers and "Wait-Estimate-S" not in waiting.headers

    with session_factory() as session:
        participant = labelling.get_participant(session, token=token)
        runs.resume(session, run=runs.get_run(session, run_id))
        now = utcnow()
        claimed = store.claim_run(session, worker_id="w1", lease_s=3600, now=now)
        assert claimed is not None and claimed.id == run_id
        add_rating_queries(session, run_id=run_id, segment=real_segment, clip=real_clip, n=1)
        # Resumed: clips come, the clock goes on from where it stood; the pause is counted.
        assert labelling.next_queries(session, participant=participant, now=now).queries
        assignment = participant.assignments[0]
        assert assignment.paused_since is None and assignment.ended_early is None
        assert assignment.paused_s == pytest.approx((now - t2).total_seconds())
        assert assignment.ends_at == t0 + timedelta(minutes=TIMED_MINUTES) + (now - t2)
        assert _labels(session, participant) == 2


def test_a_run_pausing_at_its_rollout_end_is_paused_to_its_participants_already(
    session_factory: sessionmaker[Session],
) -> None:
    now = utcnow()
    with session_factory() as session:
        _, (participant,) = timed_study(session, n=1)
        run_id = enter_condition(session, participant, now).run_id
        heartbeat.beat(session, worker_id="w1", run_id=None, beat_s=3600, now=now)
        assert store.claim_run(session, worker_id="w1", lease_s=3600, now=now).id == run_id
        runs.pause(session, run=runs.get_run(session, run_id))  # its worker has yet to let it go
        info = admission.wait_info(session, participant=participant, run_id=run_id, since=now, now=now)
        assert (info.paused, info.place, info.estimated_wait_s) == (True, None, None)
        runs.resume(session, run=runs.get_run(session, run_id))  # withdrawn before the worker got there
        info = admission.wait_info(session, participant=participant, run_id=run_id, since=now, now=now)
        assert (info.paused, info.place) == (False, None)  # its worker holds it: clips are coming


def test_a_paused_run_that_is_stopped_instead_ends_the_condition_as_run_stopped_and_they_move_on(
    session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    t0 = utcnow() - timedelta(minutes=30)
    with session_factory() as session:
        paused, _ = _paused_mid_condition(session, real_segment, real_clip, t0)
        assignment = paused.assignments[0]
        runs.stop(session, run=runs.get_run(session, assignment.run_id))  # paused: stopped at once
        session.expire_all()
        t3 = t0 + timedelta(minutes=5)
        assert labelling.next_queries(session, participant=paused, now=t3).queries == []
        assignment = paused.assignments[0]
        # Ended at the pause's start: three minutes paused are not active time; flagged with the cause.
        assert (assignment.ended_early, assignment.ends_at, assignment.paused_s) == (EarlyEnd.run_stopped.value, t3, 180.0)
        with pytest.raises(Conflict, match="time is up"):
            labelling.next_queries(session, participant=paused, now=t3)
        state = flow.current_state(session, participant=paused, now=t3)
        after = flow.advance(session, participant=paused, from_index=state.stage.index, now=t3)
        assert after.stage.index == state.stage.index + 1
        assert _labels(session, paused) == 2
        text = b"".join(tables.iter_csv(session, experiment_id=paused.experiment_id, table="sessions")).decode()
        row = next(r for r in csv.DictReader(io.StringIO(text.lstrip("\ufeff"))) if r["participant_code"] == paused.code)
        assert (row["condition_1_ended_early"], row["condition_1_active_minutes"], row["condition_1_labels"]) == (
            "run_stopped", "2.0", "2"
        )
