"""The experiment form: its defaults, every problem shown at once with nothing stored, and no NUL
in any text, from the web form and from the CLI's experiment file; and the helpers that fill it in
and post it as a browser does."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app import cli
from app.conditions import parse_conditions
from app.experiments import forms
from app.models import Experiment
from tests.app.conftest import page_csrf
from tests.conftest import CLASSES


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


def edit(client: TestClient, experiment_id: int, **overrides: str) -> Any:
    token = page_csrf(client, f"/experiments/{experiment_id}")
    return client.post(
        f"/experiments/{experiment_id}/edit",
        data={"csrf_token": token, **experiment_form(**overrides)},
        follow_redirects=False,
    )


def post_form(client: TestClient, **overrides: str) -> Any:
    token = page_csrf(client, "/experiments/new")
    return client.post("/experiments/new", data={"csrf_token": token, **experiment_form(**overrides)})


SPEC = {
    "name": "Hopper backflip", "env_id": "Hopper-v5", "conditions": [{"kind": "preference"}],
}


def create_from_file(
    tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str], suffix: str = ".json"
) -> tuple[int, str]:
    path = tmp_path / f"experiment{suffix}"
    path.write_text(text, encoding="utf-8")
    code = cli.main(["experiments", "create", "--file", str(path)])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    if code != 0:
        assert out == ""
    return code, err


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
    with pytest.raises(forms.FormErrors) as caught:
        forms.parse_experiment_form(experiment_form(env_id="Nope-v0", env_kwargs="{", condition_0_n_classes="99"))
    assert {"env_id", "env_kwargs", "condition_0"} <= set(caught.value.errors)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"name": "Hopper\x00backflip"}, "name"),
        ({"instructions": "Make it \x00flip."}, "instructions"),
        ({"condition_0_class_labels": "bad\x00, good"}, "conditions"),
        ({"env_kwargs": '{"xml_file": "hopper.xml\\u0000"}'}, "env_kwargs"),
    ],
)
def test_the_form_refuses_nul_in_any_text(
    researcher_client: TestClient, session_factory: sessionmaker[Session], overrides: dict[str, str], field: str
) -> None:
    response = post_form(researcher_client, **overrides)
    assert response.status_code == 422, response.text
    assert f'id="{field}-error"' in response.text and "NUL" in response.text
    assert count(session_factory, Experiment) == 0


@pytest.mark.parametrize(
    "fields",
    [{"name": "a\x00b"}, {"instructions": "x\x00"}, {"conditions": [{"kind": "rating", "n_classes": 2,
                                                                       "class_labels": ["bad\x00", "good"]}]}],
)
def test_the_cli_refuses_nul_in_any_text(
    cli_env: Any, session_factory: sessionmaker[Session], tmp_path: Path, capsys: pytest.CaptureFixture[str],
    fields: dict[str, Any],
) -> None:
    code, err = create_from_file(tmp_path, json.dumps({**SPEC, **fields}), capsys)
    assert code == 2 and "NUL" in err, err
    assert count(session_factory, Experiment) == 0
