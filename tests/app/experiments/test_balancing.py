"""Adding participants: condition orders balanced over all of them, a waiting run and an assignment
per condition, by hand or through the form."""

from __future__ import annotations

import random
from collections import Counter
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions, parse_conditions
from app.errors import Invalid
from app.experiments import balancing
from app.models import Assignment, Experiment, Participant, Run, RunStatus
from tests.app.conftest import page_csrf
from tests.app.experiments.test_forms import count, create


def make_experiment(session: Session, conditions: list[Any] | None = None, **fields: Any) -> Experiment:
    experiment = Experiment(
        name="study", env_id="HalfCheetah-v5", env_kwargs={},
        conditions=dump_conditions(conditions or [RatingCondition(n_classes=2), PreferenceCondition()]), **fields,
    )
    session.add(experiment)
    session.commit()
    return experiment


def orders(session: Session, experiment: Experiment) -> Counter[tuple[str, ...]]:
    result: Counter[tuple[str, ...]] = Counter()
    for participant in session.scalars(select(Participant).where(Participant.experiment_id == experiment.id)):
        runs = [session.get(Run, a.run_id) for a in participant.assignments]
        result[tuple(r.feedback_kind for r in runs if r is not None)] += 1
    return result


def test_add_participants_balances_condition_orders(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        experiment = make_experiment(session)
        added = balancing.add_participants(session, experiment=experiment, n=10, rng=random.Random(1))
        assert len(added) == 10
        assert orders(session, experiment) == {("rating", "preference"): 5, ("preference", "rating"): 5}
        balancing.add_participants(session, experiment=experiment, n=3, rng=random.Random(2))
        counts = orders(session, experiment)
        assert sum(counts.values()) == 13
        assert abs(counts[("rating", "preference")] - counts[("preference", "rating")]) <= 1
        for _ in range(5):  # one at a time, as a researcher adding latecomers
            balancing.add_participants(session, experiment=experiment, n=1, rng=random.Random())
            counts = orders(session, experiment)
            assert abs(counts[("rating", "preference")] - counts[("preference", "rating")]) <= 1


def test_first_participants_order_depends_on_the_rng(session_factory: sessionmaker[Session]) -> None:
    firsts = set()
    with session_factory() as session:
        for seed in range(12):
            experiment = make_experiment(session)
            balancing.add_participants(session, experiment=experiment, n=1, rng=random.Random(seed))
            firsts.update(orders(session, experiment))
    assert firsts == {("rating", "preference"), ("preference", "rating")}


def test_three_conditions_use_every_order_evenly(session_factory: sessionmaker[Session]) -> None:
    conditions = [RatingCondition(n_classes=2), RatingCondition(n_classes=4), PreferenceCondition()]
    with session_factory() as session:
        experiment = make_experiment(session, conditions)
        balancing.add_participants(session, experiment=experiment, n=12, rng=random.Random(0))
        assert sorted(balancing.order_counts(session, experiment=experiment).values()) == [2] * 6


def test_add_participants_creates_waiting_runs_and_assignments(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        experiment = make_experiment(session, total_steps=123_000)
        participants = balancing.add_participants(session, experiment=experiment, n=4, rng=random.Random(0))
        conditions = parse_conditions(experiment.conditions)
        for participant in participants:
            assert len(participant.token) >= 43  # 256 random bits, URL-safe
            assert 4 <= len(participant.code) <= 16 and participant.stage_index == 0
            assignments = session.scalars(
                select(Assignment).where(Assignment.participant_id == participant.id).order_by(Assignment.position)
            ).all()
            assert [a.position for a in assignments] == [0, 1]
            assert all(a.started_at is None and a.ends_at is None for a in assignments)
            runs = [session.get(Run, a.run_id) for a in assignments]
            assert len({r.id for r in runs if r}) == 2  # a run of their own per condition
            assert all(r is not None and r.status == RunStatus.waiting.value for r in runs)
            assert all(r is not None and r.total_steps == 123_000 for r in runs)
            assert sorted(r.feedback_kind for r in runs if r) == ["preference", "rating"]
            rating = next(r for r in runs if r and r.feedback_kind == "rating")
            assert (rating.n_classes, rating.class_labels) == (2, list(conditions[0].class_labels))  # type: ignore[union-attr]
        assert len({p.code for p in participants}) == 4
        assert len({p.token for p in participants}) == 4


@pytest.mark.parametrize("n", [0, -1, balancing.MAX_PARTICIPANTS_AT_ONCE + 1])
def test_add_participants_refuses_bad_counts(session_factory: sessionmaker[Session], n: int) -> None:
    with session_factory() as session:
        experiment = make_experiment(session)
        with pytest.raises(Invalid):
            balancing.add_participants(session, experiment=experiment, n=n, rng=random.Random(0))
        assert session.scalar(select(func.count()).select_from(Participant)) == 0


def test_add_participants_through_the_form(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    token = page_csrf(researcher_client, f"/experiments/{experiment_id}")
    response = researcher_client.post(
        f"/experiments/{experiment_id}/participants", data={"csrf_token": token, "n": "4"}, follow_redirects=False
    )
    assert response.status_code == 303
    page = researcher_client.get(f"/experiments/{experiment_id}").text
    with session_factory() as session:
        participants = session.scalars(select(Participant).where(Participant.experiment_id == experiment_id)).all()
        assert len(participants) == 4
        for p in participants:
            assert p.code in page
            assert f"/p/{p.token}" in page
    assert page.count("<td>rating-2 → preference</td>") == 2
    assert page.count("<td>preference → rating-2</td>") == 2
    assert "not started" in page
    bad = researcher_client.post(f"/experiments/{experiment_id}/participants", data={"csrf_token": token, "n": "x"})
    assert bad.status_code == 422 and "whole number" in bad.text
    assert count(session_factory, Participant) == 4
