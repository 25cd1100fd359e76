"""Experiments through the researcher's forms: created, edited until they start, cloned and
archived; a CSRF token on every change; the API's list."""

from __future__ import annotations

import random

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.errors import Conflict
from app.experiments import balancing, forms, service
from app.models import Experiment, Participant, Run, RunStatus, SampleVideo, utcnow
from tests.app.conftest import page_csrf
from tests.app.experiments.test_forms import count, create, edit, experiment_form, get
from tests.app.experiments.test_samples import upload
from trainer.rl.render import EncodedClip


def test_create_experiment_through_the_form(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    experiment = get(session_factory, experiment_id)
    assert experiment.name == "Hopper backflip"
    assert experiment.env_id == "Hopper-v5"
    assert experiment.env_kwargs == {"terminate_when_unhealthy": False}
    assert experiment.instructions == "Make the hopper do a **backflip**."
    assert experiment.conditions == [
        {"kind": "rating", "class_labels": ["bad", "good"]},
        {"kind": "preference"},
    ]
    assert experiment.ground_truth_meaningful is False
    assert (experiment.condition_minutes, experiment.break_minutes, experiment.practice_queries) == (30, 10, 3)
    assert (experiment.total_steps, experiment.queue_size, experiment.retrain_every) == (4_000_000, 10, 10)
    assert experiment.query_selection == "disagreement" and experiment.flow == "study"
    assert experiment.started_at is None and not experiment.archived
    page = researcher_client.get(f"/experiments/{experiment_id}?notice=created")
    assert "Experiment created." in page.text
    assert "<strong>backflip</strong>" in page.text  # instructions rendered from Markdown
    assert "Hopper backflip" in researcher_client.get("/").text


@pytest.mark.parametrize("token", [None, "", "not-the-token"])
def test_form_post_without_valid_csrf_token_is_refused_and_changes_nothing(
    researcher_client: TestClient, session_factory: sessionmaker[Session], token: str | None  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    data = experiment_form(name="changed")
    if token is not None:
        data["csrf_token"] = token
    for path in ("/experiments/new", f"/experiments/{experiment_id}/edit"):
        response = researcher_client.post(path, data=data, follow_redirects=False)
        assert response.status_code == 403
        assert "security token is missing or out of date" in response.text
    for action in ("archive", "clone", "participants"):
        response = researcher_client.post(
            f"/experiments/{experiment_id}/{action}", data={**({"csrf_token": token} if token else {}), "n": "3"}
        )
        assert response.status_code == 403
    response = researcher_client.post(
        f"/experiments/{experiment_id}/samples", files={"video": ("a.mp4", b"x" * 100, "video/mp4")},
        data={"csrf_token": token} if token else {},
    )
    assert response.status_code == 403
    assert count(session_factory, Experiment) == 1
    assert count(session_factory, Participant) == 0
    assert count(session_factory, SampleVideo) == 0
    experiment = get(session_factory, experiment_id)
    assert experiment.name == "Hopper backflip" and not experiment.archived


def test_csrf_token_also_accepted_as_header(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    token = page_csrf(researcher_client)
    response = researcher_client.post(
        f"/experiments/{experiment_id}/archive", headers={"x-csrf-token": token}, follow_redirects=False
    )
    assert response.status_code == 303
    assert get(session_factory, experiment_id).archived


def test_edit_experiment(researcher_client: TestClient, session_factory: sessionmaker[Session]) -> None:  # noqa: F811
    experiment_id = create(researcher_client)
    page = researcher_client.get(f"/experiments/{experiment_id}/edit")
    assert page.status_code == 200 and 'value="Hopper backflip"' in page.text
    response = edit(
        researcher_client, experiment_id, name="Swimmer", env_id="Swimmer-v5", env_kwargs="{}",
        ground_truth_meaningful="on", condition_0_n_classes="3", condition_0_class_labels="bad, ok, good",
        condition_minutes="20",
    )
    assert response.status_code == 303
    experiment = get(session_factory, experiment_id)
    assert (experiment.name, experiment.env_id, experiment.env_kwargs) == ("Swimmer", "Swimmer-v5", {})
    assert experiment.ground_truth_meaningful is True
    assert experiment.conditions[0] == {"kind": "rating", "class_labels": ["bad", "ok", "good"]}  # counted, not stored
    assert experiment.condition_minutes == 20


def test_bad_edit_stores_nothing(researcher_client: TestClient, session_factory: sessionmaker[Session]) -> None:  # noqa: F811
    experiment_id = create(researcher_client)
    response = edit(researcher_client, experiment_id, name="changed", env_id="Nope-v0")
    assert response.status_code == 422 and 'id="env_id-error"' in response.text
    assert get(session_factory, experiment_id).name == "Hopper backflip"


def test_edit_refused_after_start(researcher_client: TestClient, session_factory: sessionmaker[Session]) -> None:  # noqa: F811
    experiment_id = create(researcher_client)
    with session_factory() as session:
        session.get(Experiment, experiment_id).started_at = utcnow()  # type: ignore[union-attr]
        session.commit()
    page = researcher_client.get(f"/experiments/{experiment_id}/edit")
    assert page.status_code == 409
    assert "can no longer be edited" in page.text and "Clone it" in page.text
    assert 'name="name"' not in page.text  # no form to fill in vain
    response = edit(researcher_client, experiment_id, name="changed")
    assert response.status_code == 409 and "can no longer be edited" in response.text
    assert get(session_factory, experiment_id).name == "Hopper backflip"
    experiment_page = researcher_client.get(f"/experiments/{experiment_id}").text
    assert f'href="/experiments/{experiment_id}/edit"' not in experiment_page
    with session_factory() as session:
        with pytest.raises(Conflict):
            service.update_experiment(
                session, experiment=session.get(Experiment, experiment_id),  # type: ignore[arg-type]
                data=forms.parse_experiment_form(experiment_form(name="x")),
            )


def test_conditions_fixed_once_participants_exist(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    with session_factory() as session:
        balancing.add_participants(session, experiment=session.get(Experiment, experiment_id), n=2, rng=random.Random(0))  # type: ignore[arg-type]
    response = edit(researcher_client, experiment_id, condition_0_n_classes="3", condition_0_class_labels="")
    assert response.status_code == 409 and "conditions can no longer change" in response.text
    assert get(session_factory, experiment_id).conditions[0]["class_labels"] == ["bad", "good"]
    # Other settings may still change; waiting runs follow the new step budget.
    assert edit(researcher_client, experiment_id, name="renamed", total_steps="2000000").status_code == 303
    assert get(session_factory, experiment_id).name == "renamed"
    with session_factory() as session:
        assert set(session.scalars(select(Run.total_steps).where(Run.experiment_id == experiment_id))) == {2_000_000}


def test_training_settings_fixed_once_the_trainer_took_a_run(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    with session_factory() as session:
        balancing.add_participants(session, experiment=session.get(Experiment, experiment_id), n=1, rng=random.Random(0))  # type: ignore[arg-type]
        session.scalars(select(Run)).first().status = RunStatus.running.value  # type: ignore[union-attr]
        session.commit()
    response = edit(researcher_client, experiment_id, env_id="Walker2d-v5", env_kwargs="{}")
    assert response.status_code == 409 and "Environment id" in response.text
    assert get(session_factory, experiment_id).env_id == "Hopper-v5"
    assert edit(researcher_client, experiment_id, instructions="clearer").status_code == 303


def test_clone_copies_the_configuration_not_the_participants(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_clip: EncodedClip  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    upload(researcher_client, experiment_id, real_clip.video)
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        balancing.add_participants(session, experiment=experiment, n=2, rng=random.Random(0))  # type: ignore[arg-type]
        experiment.started_at = utcnow()  # type: ignore[union-attr]
        experiment.trainer_config = {"seed": 7}  # type: ignore[union-attr]
        session.commit()
    token = page_csrf(researcher_client, f"/experiments/{experiment_id}")
    response = researcher_client.post(
        f"/experiments/{experiment_id}/clone", data={"csrf_token": token}, follow_redirects=False
    )
    assert response.status_code == 303
    copy_id = int(response.headers["location"].split("/")[2])
    assert response.headers["location"] == f"/experiments/{copy_id}/edit"
    original, copy = get(session_factory, experiment_id), get(session_factory, copy_id)
    assert copy.name == "Copy of Hopper backflip"
    for field in ("env_id", "env_kwargs", "instructions", "conditions", "total_steps", "flow", "trainer_config",
                  "condition_minutes", "ground_truth_meaningful", "questionnaire_after_condition"):
        assert getattr(copy, field) == getattr(original, field), field
    assert copy.started_at is None
    with session_factory() as session:
        assert session.scalar(select(func.count()).where(Participant.experiment_id == copy_id)) == 0
        assert session.scalar(select(func.count()).where(Run.experiment_id == copy_id)) == 0
        samples = session.scalars(select(SampleVideo).where(SampleVideo.experiment_id == copy_id)).all()
        assert [s.video for s in samples] == [real_clip.video]
    assert researcher_client.get(f"/experiments/{copy_id}/edit").status_code == 200  # editable


def test_archive_hides_from_overview_and_unarchive_restores(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client, name="To archive")
    token = page_csrf(researcher_client)
    response = researcher_client.post(f"/experiments/{experiment_id}/archive", data={"csrf_token": token})
    assert response.status_code == 200 and "Experiment archived" in response.text
    assert get(session_factory, experiment_id).archived
    overview = researcher_client.get("/").text
    assert 'id="archived-heading"' in overview
    assert f'action="/experiments/{experiment_id}/unarchive"' in overview
    assert f'id="experiment-{experiment_id}"' not in overview
    # An archived experiment takes no new participants.
    response = researcher_client.post(
        f"/experiments/{experiment_id}/participants", data={"csrf_token": token, "n": "2"}
    )
    assert response.status_code == 409 and "archived" in response.text
    assert count(session_factory, Participant) == 0
    researcher_client.post(f"/experiments/{experiment_id}/unarchive", data={"csrf_token": token})
    assert not get(session_factory, experiment_id).archived
    assert f'id="experiment-{experiment_id}"' in researcher_client.get("/").text


def test_api_lists_experiments(researcher_client: TestClient) -> None:  # noqa: F811
    experiment_id = create(researcher_client)
    listed = researcher_client.get("/api/researcher/experiments").json()
    assert [(e["id"], e["name"], e["archived"]) for e in listed] == [(experiment_id, "Hopper backflip", False)]
