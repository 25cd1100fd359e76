"""The participant table: labels per condition, time left and stage, on the page and in the API,
never cached."""

from __future__ import annotations

import random
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app.experiments import balancing, roster
from app.models import Experiment, Label, utcnow
from tests.app.experiments.test_forms import create
from tests.conftest import add_rating_queries
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData


def test_pages_that_list_participants_links_are_not_stored(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        assert experiment is not None
        balancing.add_participants(session, experiment=experiment, n=1, rng=random.Random(0))
    for path in (f"/experiments/{experiment_id}", f"/api/researcher/experiments/{experiment_id}/participants"):
        response = researcher_client.get(path)
        assert response.status_code == 200 and "/p/" in response.text, path
        assert response.headers["cache-control"] == "no-store", path


def test_participant_table_counts_labels_and_time_left(
    researcher_client: TestClient,  # noqa: F811
    session_factory: sessionmaker[Session],
    real_segment: SegmentData,
    real_clip: EncodedClip,
) -> None:
    experiment_id = create(researcher_client)
    now = utcnow()
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        participant, other = balancing.add_participants(session, experiment=experiment, n=2, rng=random.Random(0))  # type: ignore[arg-type]
        first = participant.assignments[0]
        first.started_at, first.ends_at = now - timedelta(minutes=5), now + timedelta(minutes=25)
        participant.stage_index, participant.stage_started_at = 3, first.started_at  # consent, samples, practice, condition
        experiment.started_at = first.started_at  # type: ignore[union-attr]
        query_ids = add_rating_queries(session, run_id=first.run_id, segment=real_segment, clip=real_clip, n=6)
        kinds = [{}, {}, {}, {"undone_at": now}, {"skipped": True}, {"practice": True}]
        for i, (query_id, extra) in enumerate(zip(query_ids, kinds, strict=True)):
            session.add(Label(client_id=f"c{i}", query_id=query_id, participant_id=participant.id,
                              run_id=first.run_id, rating=1, **extra))
        session.commit()
        rows = roster.participant_rows(session, experiment=experiment, now=now)  # type: ignore[arg-type]
        row = next(r for r in rows if r.participant.id == participant.id)
        first_name = row.conditions[0].name
        assert [c.labels for c in row.conditions] == [3, 0]  # undone, skipped and practice left out
        assert row.seconds_left == pytest.approx(25 * 60)
        assert row.stage.startswith("condition 1")
        other_row = next(r for r in rows if r.participant.id == other.id)
        assert other_row.seconds_left is None and other_row.stage == "not started"
        assert [c.labels for c in other_row.conditions] == [0, 0]
    page = researcher_client.get(f"/experiments/{experiment_id}").text
    assert f'<td class="num" data-condition="{first_name}">3</td>' in page
    assert "25:00" in page or "24:59" in page
    api = researcher_client.get(f"/api/researcher/experiments/{experiment_id}/participants").json()
    mine = next(p for p in api if p["code"] == row.participant.code)
    assert mine["labels"][first_name] == 3 and mine["stage_index"] == 3
    assert mine["link"].endswith(f"/p/{row.participant.token}")
