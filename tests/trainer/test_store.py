"""The trainer's database side: claiming runs, leases, which labels train."""

from __future__ import annotations

import uuid
from datetime import datetime, timedelta

from fastapi.testclient import TestClient
from sqlalchemy import update
from sqlalchemy.orm import Session, sessionmaker

from app.models import Run, RunStatus, utcnow
from tests.conftest import Study
from trainer import store


def test_a_queued_run_is_claimed_by_one_worker_only(session_factory: sessionmaker[Session], study: Study) -> None:
    with session_factory() as a, session_factory() as b:
        first = store.claim_run(a, worker_id="a", lease_s=60)
        second = store.claim_run(b, worker_id="b", lease_s=60)
    assert first is not None and first.id == study.run_id and first.worker_id == "a"
    assert second is None


def test_an_expired_lease_lets_another_worker_take_the_run(
    session_factory: sessionmaker[Session], study: Study
) -> None:
    with session_factory() as session:
        assert store.claim_run(session, worker_id="a", lease_s=60) is not None
        later = utcnow() + timedelta(seconds=61)
        taken = store.claim_run(session, worker_id="b", lease_s=60, now=later)
        assert taken is not None and taken.worker_id == "b"
        # The old worker finds out when it next renews.
        assert not store.renew_lease(session, run_id=study.run_id, worker_id="a", lease_s=60, env_steps=10)
        assert store.renew_lease(session, run_id=study.run_id, worker_id="b", lease_s=60, env_steps=10)


def test_finished_runs_are_not_claimed(session_factory: sessionmaker[Session], study: Study) -> None:
    with session_factory() as session:
        store.claim_run(session, worker_id="a", lease_s=60)
        store.finish_run(session, run_id=study.run_id, worker_id="a", status=RunStatus.done, env_steps=5)
        assert session.get(Run, study.run_id, populate_existing=True).env_steps == 5
        assert store.claim_run(session, worker_id="b", lease_s=60, now=utcnow() + timedelta(days=1)) is None


def test_released_run_is_queued_again(session_factory: sessionmaker[Session], study: Study) -> None:
    with session_factory() as session:
        store.claim_run(session, worker_id="a", lease_s=60)
        store.release_run(session, run_id=study.run_id, worker_id="a", env_steps=7)
        run = session.get(Run, study.run_id, populate_existing=True)
        assert (run.status, run.worker_id, run.env_steps) == ("queued", None, 7)


def test_only_current_real_labels_train(
    client: TestClient, session_factory: sessionmaker[Session], study: Study, real_segment
) -> None:
    url = f"/api/participant/{study.token}/labels"
    given = []
    for rating in (0, 3, 2):
        query_id = client.get(f"/api/participant/{study.token}/next").json()["query_id"]
        r = client.post(url, json={"id": uuid.uuid4().hex, "query_id": query_id, "rating": rating})
        given.append(r.json())
    client.delete(f"/api/participant/{study.token}/labels/last")  # undo the 2
    query_id = client.get(f"/api/participant/{study.token}/next").json()["query_id"]
    client.post(url, json={"id": uuid.uuid4().hex, "query_id": query_id, "skip": True})

    with session_factory() as session:
        labels = store.load_rating_labels(session, run_id=study.run_id)
        count, newest = store.trainable_label_stats(session, run_id=study.run_id)
    assert labels.ratings.tolist() == [0, 3]
    with session_factory() as session:
        assert store.trainable_label_ids(session, run_id=study.run_id, kind="rating") == labels.label_ids
    assert labels.observations.shape == (2, 30, 17) and labels.actions.shape == (2, 30, 6)
    assert labels.observations[0].tolist() == real_segment.observations.tolist()
    assert count == 2 and newest is not None


def _people_study(session_factory: sessionmaker[Session], *, started: bool) -> int:
    """A study run whose participant has (or has not) started; returns the run id."""
    from app.conditions import RatingCondition, dump_conditions
    from app.experiments.records import assign, create_participant, create_run
    from app.models import Experiment

    with session_factory() as session:
        experiment = Experiment(name="s", env_id="HalfCheetah-v5", conditions=dump_conditions([RatingCondition(n_classes=2)]))
        session.add(experiment)
        session.flush()
        run = create_run(session, experiment=experiment, condition=RatingCondition(n_classes=2))
        participant = create_participant(session, experiment=experiment)
        assign(session, participant=participant, run=run, position=0)
        if started:
            participant.stage_started_at = utcnow()
        session.commit()
        return run.id


def test_runs_with_people_waiting_are_claimed_first(session_factory: sessionmaker[Session]) -> None:
    idle = _people_study(session_factory, started=False)
    busy = _people_study(session_factory, started=True)
    assert idle < busy
    with session_factory() as session:
        assert store.claim_run(session, worker_id="a", lease_s=60).id == busy
        assert store.claim_run(session, worker_id="b", lease_s=60).id == idle


def test_a_run_nobody_labels_yields_to_one_people_wait_for(session_factory: sessionmaker[Session]) -> None:
    idle = _people_study(session_factory, started=False)
    with session_factory() as session:
        store.claim_run(session, worker_id="a", lease_s=60)
        assert not store.should_yield(session, run_id=idle)  # nobody is waiting
    busy = _people_study(session_factory, started=True)
    with session_factory() as session:
        assert store.should_yield(session, run_id=idle)
        assert not store.should_yield(session, run_id=busy)


def test_concurrent_workers_claim_each_run_exactly_once(session_factory: sessionmaker[Session]) -> None:
    from concurrent.futures import ThreadPoolExecutor

    run_ids = {_people_study(session_factory, started=False) for _ in range(12)}

    def claim_all(worker: str) -> list[int]:
        claimed = []
        with session_factory() as session:
            while (run := store.claim_run(session, worker_id=worker, lease_s=60)) is not None:
                claimed.append(run.id)
        return claimed

    with ThreadPoolExecutor(max_workers=6) as pool:
        results = list(pool.map(claim_all, [f"w{i}" for i in range(6)]))
    claimed = [run_id for result in results for run_id in result]
    assert sorted(claimed) == sorted(run_ids)


def _two_condition_participants(session_factory: sessionmaker[Session]) -> tuple[list[int], list[int]]:
    """Two participants of a study (rating, then preference) who arrived in order, both in their
    first condition now. Returns each one's runs, in their condition order."""
    from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
    from app.experiments.records import assign, create_participant, create_run
    from app.models import Experiment
    from app.participants import flow

    conditions = [RatingCondition(n_classes=2), PreferenceCondition()]
    with session_factory() as session:
        experiment = Experiment(name="s", env_id="HalfCheetah-v5", flow="study", practice_queries=0,
                                condition_minutes=10, conditions=dump_conditions(conditions))  # fmt: skip
        session.add(experiment)
        session.flush()
        people = []
        for _ in range(2):
            participant = create_participant(session, experiment=experiment)
            runs = [create_run(session, experiment=experiment, condition=c) for c in conditions]
            for position, run in enumerate(runs):
                assign(session, participant=participant, run=run, position=position)
            people.append((participant, [r.id for r in runs]))
        session.commit()
        now = utcnow()
        for participant, _ in people:
            flow.start(session, participant=participant, now=now)
            first = next(s.index for s in flow.stages_of(session, participant) if s.kind == "condition")
            flow.enter_stage(session, participant=participant, index=first, now=now)
        return people[0][1], people[1][1]


def test_a_participants_current_condition_is_claimed_before_anyones_later_one(
    session_factory: sessionmaker[Session],
) -> None:
    first, second = _two_condition_participants(session_factory)
    # By id the first participant's second run comes before the second participant's current one.
    assert first[1] < second[0]
    with session_factory() as session:
        claimed = [store.claim_run(session, worker_id=f"w{i}", lease_s=60).id for i in range(4)]
    assert claimed == [first[0], second[0], first[1], second[1]]


def test_a_later_condition_yields_to_a_current_one_and_current_ones_never_to_each_other(
    session_factory: sessionmaker[Session],
) -> None:
    first, second = _two_condition_participants(session_factory)
    with session_factory() as session:
        # Two workers took the first participant's runs before anyone else needed a worker.
        for run_id in first:
            session.execute(update(Run).where(Run.id == run_id).values(status=RunStatus.running.value, worker_id="w"))
        session.commit()
        assert store.should_yield(session, run_id=first[1])  # the second participant waits
        assert not store.should_yield(session, run_id=first[0])  # its participant labels it now
        session.execute(update(Run).where(Run.id == second[0]).values(status=RunStatus.running.value, worker_id="x"))
        session.commit()
        assert not store.should_yield(session, run_id=first[1])  # nobody needs a worker sooner


def test_a_runs_clips_are_needed_from_the_study_start_through_practice_to_the_end_of_its_condition(
    session_factory: sessionmaker[Session], study: Study
) -> None:
    """The one rule that keeps a run past its steps serving (store.clips_needed): a participant in
    the study who will still label it in a timed condition, in its practice, in the condition
    with time left, or before them; nobody once its time is up, they moved on or left."""
    from app.conditions import RatingCondition, dump_conditions
    from app.experiments.records import assign, create_participant, create_run
    from app.models import Experiment
    from app.participants import flow
    from app.participants.capacity import NEED_LATER, NEED_NEXT, NEED_NOW

    with session_factory() as session:
        # The demo's open flow: untimed, so a run past its steps is never kept for it.
        assert store.clips_needed(session, run_id=study.run_id) is None
        conditions = [RatingCondition(n_classes=2), RatingCondition(n_classes=3)]
        experiment = Experiment(name="s", env_id="HalfCheetah-v5", flow="study", practice_queries=2,
                                condition_minutes=10, conditions=dump_conditions(conditions))  # fmt: skip
        session.add(experiment)
        session.flush()
        participant = create_participant(session, experiment=experiment)
        runs = [create_run(session, experiment=experiment, condition=c) for c in conditions]
        for position, run in enumerate(runs):
            assign(session, participant=participant, run=run, position=position)
        session.commit()
        first, second = (r.id for r in runs)

        def needs(now: datetime | None = None) -> list[int | None]:
            found = [store.clips_needed(session, run_id=run_id, now=now) for run_id in (first, second)]
            return [None if need is None else need.need for need in found]

        assert needs() == [None, None]  # not in the study yet: their runs wait
        now = utcnow()
        flow.start(session, participant=participant, now=now)  # consent
        assert needs() == [NEED_NEXT, NEED_LATER]
        stages = {(s.kind, s.position): s.index for s in flow.stages_of(session, participant)}
        flow.enter_stage(session, participant=participant, index=stages["practice", 0], now=now)
        assert needs() == [NEED_NOW, NEED_LATER]
        flow.enter_stage(session, participant=participant, index=stages["condition", 0], now=now)
        later = now + timedelta(minutes=11)
        assert needs(later) == [NEED_NOW, NEED_LATER]  # no clip on offer yet: its clock stands still
        participant.assignments[0].paused_since = None
        session.commit()
        assert needs(later) == [None, NEED_NEXT]  # its time is up: the first run is needed no more
        flow.enter_stage(session, participant=participant, index=stages["practice", 1], now=later)
        assert needs(later) == [None, NEED_NOW]
        participant.declined_at = later  # gone (as after a decline)
        session.commit()
        assert needs(later) == [None, None]
