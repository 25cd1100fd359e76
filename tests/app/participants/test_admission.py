"""Admission: a condition's clock runs only while a clip is on offer; who waits learns their place
in line and an estimated wait; a recruit who waits too long gets the "study is full" code."""

from __future__ import annotations

import csv
import io
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition, dump_conditions
from app.enrolment import service as enrolment
from app.errors import Conflict
from app.experiments.records import assign, create_participant, create_run
from app.export import tables
from app.models import Assignment, EnrolmentLink, Experiment, Label, Participant, Run, utcnow
from app.participants import admission, flow, labelling
from app.vocabulary import active_time
from tests.conftest import add_rating_queries
from trainer import heartbeat, store

MINUTES = 10


def _arrive(session: Session, *, n: int, external: bool = False) -> tuple[Experiment, list[Participant]]:
    """A study (one rating condition of MINUTES, no practice) and `n` participants, each with a run
    of their own, in the condition now (no clips anywhere yet)."""
    experiment = Experiment(name="s", env_id="HalfCheetah-v5", env_kwargs={}, flow="study", practice_queries=0,
                            condition_minutes=MINUTES, conditions=dump_conditions([RatingCondition(n_classes=2)]))  # fmt: skip
    session.add(experiment)
    session.flush()
    people = []
    for i in range(n):
        participant = create_participant(session, experiment=experiment)
        if external:
            participant.external_id = f"prolific-{i}"
        assign(session, participant=participant, run=create_run(session, experiment=experiment,
               condition=RatingCondition(n_classes=2)), position=0)  # fmt: skip
        people.append(participant)
    session.commit()
    return experiment, people


def _enter_condition(session: Session, participant: Participant, now) -> Assignment:  # type: ignore[no-untyped-def]
    flow.start(session, participant=participant, now=now)
    index = next(s.index for s in flow.stages_of(session, participant) if s.kind == "condition")
    flow.enter_stage(session, participant=participant, index=index, now=now)
    return participant.assignments[0]


def _label(session: Session, participant: Participant, query_id: int, now) -> None:  # type: ignore[no-untyped-def]
    from app.schemas import LabelIn

    labelling.submit_label(
        session, participant=participant, data=LabelIn(id=f"label-{query_id:06d}", query_id=query_id, rating=1), now=now
    )


def test_the_clock_stands_still_until_a_clip_is_on_offer_and_whenever_the_queue_runs_dry(
    session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    t0 = utcnow()
    with session_factory() as session:
        experiment, (participant,) = _arrive(session, n=1)
        assignment = _enter_condition(session, participant, t0)
        assert (assignment.paused_since, assignment.pauses) == (t0, 1)  # no clip yet: not admitted
        # Two minutes without a clip: the condition's end moves on with them, nothing times out.
        t1 = t0 + timedelta(minutes=2)
        assert labelling.next_queries(session, participant=participant, now=t1).queries == []
        state = flow.current_state(session, participant=participant, now=t1)
        assert state.ends_at == t1 + timedelta(minutes=MINUTES)

        # A worker's clips arrive: the clock runs from the first one shown.
        (query_id,) = add_rating_queries(session, run_id=assignment.run_id, segment=real_segment, clip=real_clip, n=1)
        (query,) = labelling.next_queries(session, participant=participant, now=t1).queries
        assert query.id == query_id
        assert (assignment.paused_since, assignment.paused_s) == (None, 120.0)
        assert assignment.ends_at == t1 + timedelta(minutes=MINUTES)

        # The last clip is labelled and no more come (the worker died): the clock stops again.
        t2 = t1 + timedelta(minutes=1)
        _label(session, participant, query_id, t2)
        assert labelling.next_queries(session, participant=participant, now=t2).queries == []
        assert (assignment.paused_since, assignment.pauses) == (t2, 2)
        t3 = t2 + timedelta(minutes=30)  # long past the end the clock had
        assert flow.current_state(session, participant=participant, now=t3).ends_at == t3 + timedelta(minutes=MINUTES - 1)

        # sessions.csv: one label in one active minute; two pauses, 2 + 30 minutes.
        text = b"".join(tables.iter_csv(session, experiment_id=experiment.id, table="sessions", now=t3)).decode()
        rows = list(csv.DictReader(io.StringIO(text.lstrip("\ufeff"))))
        assert (rows[0]["condition_1_pauses"], rows[0]["condition_1_paused_minutes"]) == ("2", "32.0")
        assert rows[0]["condition_1_labels_per_minute"] == ""  # not over: no final rate yet


def test_place_in_line_and_estimated_wait_follow_the_workers(session_factory: sessionmaker[Session], real_segment, real_clip) -> None:
    now = utcnow()
    with session_factory() as session:
        _, people = _arrive(session, n=3)
        assignments = [_enter_condition(session, p, now) for p in people]
        runs = [a.run_id for a in assignments]

        def wait(i: int) -> admission.WaitInfo:
            return admission.wait_info(session, participant=people[i], run_id=runs[i], since=now, now=now)

        assert [(wait(i).place, wait(i).workers_alive, wait(i).estimated_wait_s) for i in range(3)] == [
            (1, 0, None), (2, 0, None), (3, 0, None)
        ]  # no worker: cannot be told
        # One worker takes the first arrival's run (the claim order) and makes clips for it.
        assert store.claim_run(session, worker_id="w1", lease_s=60).id == runs[0]
        heartbeat.beat(session, worker_id="w1", run_id=runs[0], beat_s=5, now=now)
        add_rating_queries(session, run_id=runs[0], segment=real_segment, clip=real_clip, n=2)
        assert labelling.next_queries(session, participant=people[0], now=now).queries
        # The others wait one condition and two conditions for it.
        assert [(wait(i).place, wait(i).estimated_wait_s) for i in (1, 2)] == [(1, MINUTES * 60), (2, 2 * MINUTES * 60)]
        # A second worker takes the next in line; the last waits for whichever is free first.
        assert store.claim_run(session, worker_id="w2", lease_s=60).id == runs[1]
        heartbeat.beat(session, worker_id="w2", run_id=runs[1], beat_s=5, now=now)
        assert wait(1).place is None  # a worker trains it: clips are coming
        assert (wait(2).place, wait(2).estimated_wait_s, wait(2).workers_alive) == (1, MINUTES * 60, 2)


def test_a_recruit_who_waits_too_long_is_told_the_study_is_full(session_factory: sessionmaker[Session]) -> None:
    now = utcnow()
    with session_factory() as session:
        experiment, (participant,) = _arrive(session, n=1, external=True)
        session.add(EnrolmentLink(experiment_id=experiment.id, slug="s", cap=10, enrolled=1, parameters=["PROLIFIC_PID"],
                                  completion_code="DONE", declined_code="NO", full_code="FULL", max_wait_minutes=3))  # fmt: skip
        session.commit()
        _enter_condition(session, participant, now)
        result = labelling.next_queries(session, participant=participant, now=now + timedelta(minutes=2))
        assert result.wait is not None and result.wait.max_wait_s == 180
        assert participant.turned_away_at is None
        with pytest.raises(Conflict) as refused:  # the page goes to the last page at once
            labelling.next_queries(session, participant=participant, now=now + timedelta(minutes=3))
        assert refused.value.code == "left_study"
        session.refresh(participant)
        assert participant.turned_away_at is not None
        assert flow.current_state(session, participant=participant).stage.kind == "thanks"
        completion = enrolment.completion(session, participant=participant)
        assert completion is not None and (completion.code, completion.full) == ("FULL", True)
        link = session.query(EnrolmentLink).one()
        assert link.enrolled == 0  # the place is given back
        assert session.query(Label).count() == 0


def test_who_has_labelled_anything_is_never_turned_away(
    session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    now = utcnow()
    with session_factory() as session:
        experiment, (participant,) = _arrive(session, n=1, external=True)
        session.add(EnrolmentLink(experiment_id=experiment.id, slug="s", cap=10, enrolled=1, parameters=["PROLIFIC_PID"],
                                  full_code="FULL", max_wait_minutes=1))  # fmt: skip
        session.commit()
        assignment = _enter_condition(session, participant, now)
        (query_id,) = add_rating_queries(session, run_id=assignment.run_id, segment=real_segment, clip=real_clip, n=1)
        assert labelling.next_queries(session, participant=participant, now=now).queries
        _label(session, participant, query_id, now)
        assert labelling.next_queries(session, participant=participant, now=now).queries == []  # the page asks at once
        later = now + timedelta(hours=1)  # the queue ran dry long ago
        assert labelling.next_queries(session, participant=participant, now=later).queries == []
        assert labelling.next_queries(session, participant=participant, now=later + timedelta(hours=1)).wait is not None
        session.refresh(participant)
        assert participant.turned_away_at is None
        assert flow.current_state(session, participant=participant).stage.kind == "condition"


def test_a_condition_whose_run_has_ended_is_over_once_its_last_clip_is_answered(
    session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    """A run that is done (or failed) makes no more clips: its participant is not left waiting
    for one with the clock standing still for good, but moves on from when the last was answered."""
    t0 = utcnow()
    with session_factory() as session:
        _, (participant,) = _arrive(session, n=1)
        assignment = _enter_condition(session, participant, t0)
        first, second = add_rating_queries(session, run_id=assignment.run_id, segment=real_segment, clip=real_clip, n=2)
        assert labelling.next_queries(session, participant=participant, now=t0).queries
        assignment.run.status = "done"
        session.commit()
        # Clips are left for them: the condition goes on as timed.
        t1 = t0 + timedelta(minutes=1)
        _label(session, participant, first, t1)
        assert flow.current_state(session, participant=participant, now=t1).ends_at == t0 + timedelta(minutes=MINUTES)
        t2 = t0 + timedelta(minutes=2)
        _label(session, participant, second, t2)
        # None left, none coming: the condition ends when they ask for the next, and they may move on.
        assert labelling.next_queries(session, participant=participant, now=t2).queries == []
        t3 = t2 + timedelta(minutes=20)
        state = flow.current_state(session, participant=participant, now=t3)
        assert state.ends_at == t2
        with pytest.raises(Conflict, match="time is up"):
            labelling.next_queries(session, participant=participant, now=t3)
        after = flow.advance(session, participant=participant, from_index=state.stage.index, now=t3)
        assert after.stage.index == state.stage.index + 1
        assert assignment.finished_at == t3
        # Its active time is the two minutes with clips, as every page and the export count it.
        active = active_time(started_at=assignment.started_at, ends_at=assignment.ends_at,
                             finished_at=assignment.finished_at, now=t3, paused_s=assignment.paused_s)
        assert active.minutes == pytest.approx(2.0)

        # A run that failed while they waited, the queue already dry: the wait is a pause, and
        # the condition ends at their next request.
        _, (other,) = _arrive(session, n=1)
        waiting = _enter_condition(session, other, t0)
        assert labelling.next_queries(session, participant=other, now=t1).queries == []  # paused since t0
        waiting.run.status = "failed"
        session.commit()
        assert labelling.next_queries(session, participant=other, now=t2).queries == []
        assert (waiting.ends_at, waiting.paused_since, waiting.paused_s) == (t2, None, 120.0)
        with pytest.raises(Conflict, match="time is up"):
            labelling.next_queries(session, participant=other, now=t3)


def test_practice_on_a_run_that_has_ended_with_no_clip_left_is_finished(
    session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    now = utcnow()
    with session_factory() as session:
        experiment, (participant,) = _arrive(session, n=1)
        experiment.practice_queries = 2
        session.commit()
        flow.start(session, participant=participant, now=now)
        index = next(s.index for s in flow.stages_of(session, participant) if s.kind == "practice")
        flow.enter_stage(session, participant=participant, index=index, now=now)
        run = participant.assignments[0].run
        run.status = "failed"
        session.commit()
        assert flow.current_state(session, participant=participant, now=now).practice_left == 0
        # With a clip still on offer, practice goes on.
        add_rating_queries(session, run_id=run.id, segment=real_segment, clip=real_clip, n=1)
        assert flow.current_state(session, participant=participant, now=now).practice_left == 2


def test_the_estimate_follows_what_workers_hold_not_a_heartbeat_a_beat_behind(
    session_factory: sessionmaker[Session], client: TestClient
) -> None:
    """The page's figure and the API's Wait-* headers are one computation (wait_info), and it reads
    which run a worker holds from the runs' rows: a heartbeat names a claimed run up to a beat late
    and a released one a beat too long, which made the figure jump (1 minute, 30 minutes, none)."""
    now = utcnow()
    with session_factory() as session:
        _, (first, second) = _arrive(session, n=2)
        runs = [_enter_condition(session, p, now).run_id for p in (first, second)]
        token = second.token

        def hold(run_id: int | None, *, heartbeat_names: int | None) -> admission.WaitInfo:
            for run in session.query(Run).filter(Run.id.in_(runs)):
                run.status, run.worker_id = ("running", "w1") if run.id == run_id else ("queued", None)
            session.commit()
            heartbeat.beat(session, worker_id="w1", run_id=heartbeat_names, beat_s=3600, now=now)
            return admission.wait_info(session, participant=second, run_id=runs[1], since=now, now=now)

        # The worker took the first arrival's run; its heartbeat still says it polls.
        assert (hold(runs[0], heartbeat_names=None).place, hold(runs[0], heartbeat_names=None).estimated_wait_s) == (
            1, MINUTES * 60
        )
        assert hold(runs[0], heartbeat_names=runs[0]).estimated_wait_s == MINUTES * 60  # a beat later: the same
        # It let that run go (a yield, a checkpoint), its heartbeat still naming it: the worker is free,
        # and takes the first arrival's run before theirs, for one condition. The same figure.
        released = hold(None, heartbeat_names=runs[0])
        assert (released.place, released.estimated_wait_s) == (2, MINUTES * 60)
        # It took theirs: clips are coming, no figure, even before its heartbeat says so.
        info = hold(runs[1], heartbeat_names=runs[0])
        assert (info.place, info.estimated_wait_s, info.workers_alive) == (None, None, 1)

        hold(runs[0], heartbeat_names=runs[0])
        expected = admission.wait_info(session, participant=second, run_id=runs[1], since=now, now=utcnow())
    waiting = client.get(f"/api/participant/{token}/next")
    assert waiting.status_code == 204
    assert waiting.headers["Wait-Place"] == str(expected.place) == "1"
    assert abs(int(waiting.headers["Wait-Estimate-S"]) - (expected.estimated_wait_s or 0)) <= 2  # seconds apart
    with session_factory() as session:
        heartbeat.stopped(session, worker_id="w1")
    no_worker = client.get(f"/api/participant/{token}/next")  # no estimate: none shown, no figure made up
    assert no_worker.headers["Wait-Workers"] == "0" and "Wait-Estimate-S" not in no_worker.headers
