"""Experiments through the researcher's forms, sample videos, and adding participants."""

from __future__ import annotations

import random
from collections import Counter
from datetime import timedelta
from typing import Any

import pytest
from pydantic import ValidationError
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions, parse_conditions
from app.errors import Conflict, Invalid
from app.experiments import researcher as service, uploads
from app.models import Assignment, Experiment, Label, Participant, Run, RunStatus, SampleVideo, utcnow
from tests.app.conftest import page_csrf
from tests.conftest import CLASSES, add_rating_queries
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData


def experiment_form(**overrides: str) -> dict[str, str]:
    """The create form as a browser sends it: the paper's Hopper backflip study."""
    form = {
        "name": "Hopper backflip",
        "env_id": "Hopper-v5",
        "env_kwargs": '{"terminate_when_unhealthy": false}',
        "instructions": "Make the hopper do a **backflip**.",
        "ground_truth_meaningful": "",
        "condition_0_kind": "rating",
        "condition_0_n_classes": "2",
        "condition_0_class_labels": "bad, good",
        "condition_1_kind": "preference",
        "condition_1_n_classes": "",
        "condition_1_class_labels": "",
        "condition_2_kind": "",
        "condition_3_kind": "",
        "flow": "study",
        "condition_minutes": "30",
        "break_minutes": "10",
        "practice_queries": "3",
        "segment_seconds": "1.5",
        "total_steps": "4000000",
        "queue_size": "10",
        "retrain_every": "10",
        "query_selection": "disagreement",
    }
    form.update(overrides)
    return {k: v for k, v in form.items() if not (k == "ground_truth_meaningful" and v == "")}


def count(session_factory: sessionmaker[Session], model: type) -> int:
    with session_factory() as session:
        return session.scalar(select(func.count()).select_from(model)) or 0


def create(client: TestClient, **overrides: str) -> int:
    token = page_csrf(client, "/experiments/new")
    response = client.post(
        "/experiments/new", data={"csrf_token": token, **experiment_form(**overrides)}, follow_redirects=False
    )
    assert response.status_code == 303, response.text
    return int(response.headers["location"].split("/")[2].split("?")[0])


def get(session_factory: sessionmaker[Session], experiment_id: int) -> Experiment:
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        assert experiment is not None
        return experiment


def make_experiment(session: Session, conditions: list[Any] | None = None, **fields: Any) -> Experiment:
    experiment = Experiment(
        name="study", env_id="HalfCheetah-v5", env_kwargs={},
        conditions=dump_conditions(conditions or [RatingCondition(n_classes=2), PreferenceCondition()]), **fields,
    )
    session.add(experiment)
    session.commit()
    return experiment


# --- create ---------------------------------------------------------------------------------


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


def test_new_form_has_the_studys_defaults(researcher_client: TestClient) -> None:  # noqa: F811
    page = researcher_client.get("/experiments/new").text
    assert 'name="condition_minutes" type="number" value="30.0"' in page
    assert 'name="break_minutes" type="number" value="10.0"' in page
    assert 'name="total_steps" type="number" value="4000000"' in page
    assert '<option value="rating" selected>' in page and '<option value="preference" selected>' in page


def test_default_class_labels_when_left_empty(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client, condition_0_n_classes="4", condition_0_class_labels="")
    assert get(session_factory, experiment_id).conditions[0]["class_labels"] == CLASSES


@pytest.mark.parametrize(
    ("overrides", "field", "message"),
    [
        ({"env_id": "Nope-v0"}, "env_id", "unknown gymnasium environment"),
        ({"env_id": "Hopper-v99"}, "env_id", "unknown gymnasium environment"),
        ({"env_id": "CartPole-v1"}, "env_id", "not a MuJoCo environment"),
        ({"env_id": ""}, "env_id", "at least 1 character"),
        ({"env_kwargs": "{terminate: false}"}, "env_kwargs", "not valid JSON"),
        ({"env_kwargs": "[1, 2]"}, "env_kwargs", "must be a JSON object"),
        ({"env_kwargs": '{"no_such_option": 1}'}, "env_kwargs", "has no option no_such_option"),
        ({"condition_0_n_classes": "1", "condition_0_class_labels": ""}, "condition_0", "from 2 to 10, not 1"),
        ({"condition_0_n_classes": "11", "condition_0_class_labels": ""}, "condition_0", "from 2 to 10, not 11"),
        ({"condition_0_n_classes": "two"}, "condition_0", "whole number"),
        ({"condition_0_n_classes": "3"}, "condition_0", "3 classes need 3 labels, got 2"),
        ({"condition_0_class_labels": "bad, "}, "condition_0", "must not be empty"),
        ({"condition_0_class_labels": "bad, " + "g" * 10_000}, "condition_0", "at most 200 characters each"),
        ({"condition_0_kind": "", "condition_1_kind": ""}, "conditions", "at least one condition"),
        ({"condition_0_kind": "preference"}, "conditions", "each condition must differ"),
        ({"name": "  "}, "name", "at least 1 character"),
        ({"condition_minutes": "0"}, "condition_minutes", "greater than 0"),
        ({"total_steps": "lots"}, "total_steps", "valid integer"),
        ({"query_selection": "random"}, "query_selection", "'disagreement', 'entropy' or 'uniform'"),
        ({"flow": "other"}, "flow", "'study' or 'open'"),
    ],
)
def test_bad_input_shows_errors_and_stores_nothing(
    researcher_client: TestClient,  # noqa: F811
    session_factory: sessionmaker[Session],
    overrides: dict[str, str],
    field: str,
    message: str,
) -> None:
    before = count(session_factory, Experiment)
    token = page_csrf(researcher_client, "/experiments/new")
    response = researcher_client.post("/experiments/new", data={"csrf_token": token, **experiment_form(**overrides)})
    assert response.status_code == 422
    assert "Nothing was saved" in response.text
    assert f'id="{field}-error"' in response.text
    assert message in response.text.replace("&#39;", "'")
    assert count(session_factory, Experiment) == before
    # What was typed comes back, so nothing has to be typed again.
    assert 'value="Hopper backflip"' in response.text or field == "name"


def test_a_class_label_over_its_length_is_refused_where_conditions_are_parsed() -> None:
    with pytest.raises(ValidationError, match="at most 200 characters each"):
        parse_conditions([{"kind": "rating", "n_classes": 2, "class_labels": ["bad", "g" * 10_000]}])
    assert parse_conditions([{"kind": "rating", "n_classes": 2, "class_labels": ["bad", "g" * 200]}])


def test_parse_form_reports_every_problem_at_once() -> None:
    with pytest.raises(service.FormErrors) as caught:
        service.parse_experiment_form(experiment_form(env_id="Nope-v0", env_kwargs="{", condition_0_n_classes="99"))
    assert {"env_id", "env_kwargs", "condition_0"} <= set(caught.value.errors)


# --- CSRF -----------------------------------------------------------------------------------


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


# --- edit -----------------------------------------------------------------------------------


def edit(client: TestClient, experiment_id: int, **overrides: str) -> Any:
    token = page_csrf(client, f"/experiments/{experiment_id}")
    return client.post(
        f"/experiments/{experiment_id}/edit",
        data={"csrf_token": token, **experiment_form(**overrides)},
        follow_redirects=False,
    )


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
                data=service.parse_experiment_form(experiment_form(name="x")),
            )


def test_conditions_fixed_once_participants_exist(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    with session_factory() as session:
        service.add_participants(session, experiment=session.get(Experiment, experiment_id), n=2, rng=random.Random(0))  # type: ignore[arg-type]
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
        service.add_participants(session, experiment=session.get(Experiment, experiment_id), n=1, rng=random.Random(0))  # type: ignore[arg-type]
        session.scalars(select(Run)).first().status = RunStatus.running.value  # type: ignore[union-attr]
        session.commit()
    response = edit(researcher_client, experiment_id, env_id="Walker2d-v5", env_kwargs="{}")
    assert response.status_code == 409 and "Environment id" in response.text
    assert get(session_factory, experiment_id).env_id == "Hopper-v5"
    assert edit(researcher_client, experiment_id, instructions="clearer").status_code == 303


# --- clone and archive ----------------------------------------------------------------------


def test_clone_copies_the_configuration_not_the_participants(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_clip: EncodedClip  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    upload(researcher_client, experiment_id, real_clip.video)
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        service.add_participants(session, experiment=experiment, n=2, rng=random.Random(0))  # type: ignore[arg-type]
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


# --- sample videos --------------------------------------------------------------------------


def upload(client: TestClient, experiment_id: int, video: bytes, *, desired: str = "desired", name: str = "a.mp4") -> Any:
    token = page_csrf(client, f"/experiments/{experiment_id}")
    return client.post(
        f"/experiments/{experiment_id}/samples",
        data={"csrf_token": token, "desired": desired, "caption": "a clean backflip"},
        files={"video": (name, video, "video/mp4")},
        follow_redirects=False,
    )


def test_upload_sample_video(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_clip: EncodedClip  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    assert upload(researcher_client, experiment_id, real_clip.video).status_code == 303
    assert upload(researcher_client, experiment_id, real_clip.video, desired="undesired").status_code == 303
    with session_factory() as session:
        samples = session.scalars(select(SampleVideo).order_by(SampleVideo.id)).all()
        assert [(s.desired, s.caption, s.mime_type) for s in samples] == [
            (True, "a clean backflip", "video/mp4"), (False, "a clean backflip", "video/mp4"),
        ]
        first = samples[0].id
    video = researcher_client.get(f"/experiments/{experiment_id}/samples/{first}.mp4")
    assert video.status_code == 200 and video.content == real_clip.video
    assert video.headers["content-type"] == "video/mp4"
    researcher_client.cookies.clear()
    assert researcher_client.get(f"/experiments/{experiment_id}/samples/{first}.mp4", follow_redirects=False).status_code == 303


@pytest.mark.parametrize(
    "video",
    [b"", b"GIF89a" + b"\0" * 100, b"\0\0\0\x18moov" + b"\0" * 100, b"<html>" * 20, b"\0\0\0\x18ftyp"],
)
def test_upload_of_a_non_mp4_is_refused(
    researcher_client: TestClient, session_factory: sessionmaker[Session], video: bytes  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    response = upload(researcher_client, experiment_id, video, name="clip.mp4")
    assert response.status_code == 422
    assert "not an MP4 video" in response.text or "choose a video file" in response.text
    assert count(session_factory, SampleVideo) == 0


def mp4_header_then_html(video: bytes) -> bytes:
    """A real MP4's first box (ftyp), then a web page: passes a header check, holds no video."""
    size = int.from_bytes(video[:4], "big")
    return video[:size] + b"<html><body><script>alert(document.cookie)</script></body></html>" * 20


def test_upload_of_an_mp4_header_before_html_is_refused(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_clip: EncodedClip  # noqa: F811
) -> None:
    fake = mp4_header_then_html(real_clip.video)
    assert uploads.is_mp4(fake)  # the header alone would let it through
    experiment_id = create(researcher_client)
    before = count(session_factory, SampleVideo)
    response = upload(researcher_client, experiment_id, fake, name="clip.mp4")
    assert response.status_code == 422
    assert "not an MP4 video" in response.text
    assert count(session_factory, SampleVideo) == before


def test_video_problem_decodes_a_frame(real_clip: EncodedClip) -> None:
    assert uploads.video_problem(real_clip.video) is None
    assert uploads.decodes_a_frame(real_clip.video)
    assert not uploads.decodes_a_frame(mp4_header_then_html(real_clip.video))
    assert "not an MP4 video" in (uploads.video_problem(mp4_header_then_html(real_clip.video)) or "")
    assert uploads.video_problem(b"") == "choose a video file to upload"


def test_upload_over_the_size_limit_is_refused(
    researcher_client: TestClient, session_factory: sessionmaker[Session],  # noqa: F811
    real_clip: EncodedClip, monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(uploads, "MAX_SAMPLE_BYTES", len(real_clip.video) - 1)
    experiment_id = create(researcher_client)
    response = upload(researcher_client, experiment_id, real_clip.video)
    assert response.status_code in (413, 422)
    assert "at most" in response.text or "larger than" in response.text
    assert count(session_factory, SampleVideo) == 0


def test_is_mp4(real_clip: EncodedClip) -> None:
    assert uploads.is_mp4(real_clip.video)
    assert not uploads.is_mp4(b"\x1aE\xdf\xa3" + b"\0" * 60)  # WebM
    assert not uploads.is_mp4(real_clip.video[4:])


def test_samples_fixed_after_start(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_clip: EncodedClip  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    assert upload(researcher_client, experiment_id, real_clip.video).status_code == 303
    with session_factory() as session:
        session.get(Experiment, experiment_id).started_at = utcnow()  # type: ignore[union-attr]
        session.commit()
        sample_id = session.scalar(select(SampleVideo.id))
    assert upload(researcher_client, experiment_id, real_clip.video).status_code == 409
    token = page_csrf(researcher_client)
    response = researcher_client.post(
        f"/experiments/{experiment_id}/samples/{sample_id}/delete", data={"csrf_token": token}
    )
    assert response.status_code == 409
    assert count(session_factory, SampleVideo) == 1


# --- participants ---------------------------------------------------------------------------


def orders(session: Session, experiment: Experiment) -> Counter[tuple[str, ...]]:
    result: Counter[tuple[str, ...]] = Counter()
    for participant in session.scalars(select(Participant).where(Participant.experiment_id == experiment.id)):
        runs = [session.get(Run, a.run_id) for a in participant.assignments]
        result[tuple(r.feedback_kind for r in runs if r is not None)] += 1
    return result


def test_add_participants_balances_condition_orders(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        experiment = make_experiment(session)
        added = service.add_participants(session, experiment=experiment, n=10, rng=random.Random(1))
        assert len(added) == 10
        assert orders(session, experiment) == {("rating", "preference"): 5, ("preference", "rating"): 5}
        service.add_participants(session, experiment=experiment, n=3, rng=random.Random(2))
        counts = orders(session, experiment)
        assert sum(counts.values()) == 13
        assert abs(counts[("rating", "preference")] - counts[("preference", "rating")]) <= 1
        for _ in range(5):  # one at a time, as a researcher adding latecomers
            service.add_participants(session, experiment=experiment, n=1, rng=random.Random())
            counts = orders(session, experiment)
            assert abs(counts[("rating", "preference")] - counts[("preference", "rating")]) <= 1


def test_first_participants_order_depends_on_the_rng(session_factory: sessionmaker[Session]) -> None:
    firsts = set()
    with session_factory() as session:
        for seed in range(12):
            experiment = make_experiment(session)
            service.add_participants(session, experiment=experiment, n=1, rng=random.Random(seed))
            firsts.update(orders(session, experiment))
    assert firsts == {("rating", "preference"), ("preference", "rating")}


def test_three_conditions_use_every_order_evenly(session_factory: sessionmaker[Session]) -> None:
    conditions = [RatingCondition(n_classes=2), RatingCondition(n_classes=4), PreferenceCondition()]
    with session_factory() as session:
        experiment = make_experiment(session, conditions)
        service.add_participants(session, experiment=experiment, n=12, rng=random.Random(0))
        assert sorted(service.order_counts(session, experiment=experiment).values()) == [2] * 6


def test_add_participants_creates_waiting_runs_and_assignments(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        experiment = make_experiment(session, total_steps=123_000)
        participants = service.add_participants(session, experiment=experiment, n=4, rng=random.Random(0))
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


@pytest.mark.parametrize("n", [0, -1, service.MAX_PARTICIPANTS_AT_ONCE + 1])
def test_add_participants_refuses_bad_counts(session_factory: sessionmaker[Session], n: int) -> None:
    with session_factory() as session:
        experiment = make_experiment(session)
        with pytest.raises(Invalid):
            service.add_participants(session, experiment=experiment, n=n, rng=random.Random(0))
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


def test_pages_that_list_participants_links_are_not_stored(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        assert experiment is not None
        service.add_participants(session, experiment=experiment, n=1, rng=random.Random(0))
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
        participant, other = service.add_participants(session, experiment=experiment, n=2, rng=random.Random(0))  # type: ignore[arg-type]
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
        rows = service.participant_rows(session, experiment=experiment, now=now)  # type: ignore[arg-type]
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


def test_api_lists_experiments(researcher_client: TestClient) -> None:  # noqa: F811
    experiment_id = create(researcher_client)
    listed = researcher_client.get("/api/researcher/experiments").json()
    assert [(e["id"], e["name"], e["archived"]) for e in listed] == [(experiment_id, "Hopper backflip", False)]


def test_a_rendered_clip_becomes_a_sample_video(
    researcher_client: TestClient, session_factory: sessionmaker[Session], study  # noqa: F811
) -> None:
    from app.models import Clip

    experiment_id = create(researcher_client)
    with session_factory() as session:
        clip = session.scalars(select(Clip).order_by(Clip.id)).first()
        clip_id, segment_id, video = clip.id, clip.segment_id, clip.video
    token = page_csrf(researcher_client, f"/experiments/{experiment_id}")
    response = researcher_client.post(
        f"/experiments/{experiment_id}/samples/from-clip",
        data={"csrf_token": token, "clip_id": str(clip_id), "desired": "undesired", "caption": "falls over"},
        follow_redirects=False,
    )
    assert response.status_code == 303
    with session_factory() as session:
        sample = session.scalars(select(SampleVideo)).one()
        assert (sample.desired, sample.caption, sample.segment_id, sample.video) == (False, "falls over", segment_id, video)
    for bad in ("999999", "abc", ""):
        r = researcher_client.post(f"/experiments/{experiment_id}/samples/from-clip",
                                   data={"csrf_token": token, "clip_id": bad, "desired": "desired"})
        assert r.status_code in (404, 422)
    assert count(session_factory, SampleVideo) == 1


def test_the_papers_deepmind_control_walker_can_be_studied(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client, env_id="dm_control/walker-walk-v0", env_kwargs="{}")
    assert get(session_factory, experiment_id).env_id == "dm_control/walker-walk-v0"
