"""Every error body carries a stable machine-readable `code` beside its message, the codes a
program branches on are the documented ones, and docs/api.md lists exactly the codes there are."""

from __future__ import annotations

import re
import uuid
from datetime import timedelta
from pathlib import Path

from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition
from app.errors import ErrorCode
from app.models import Assignment, Participant, utcnow
from tests.app.participants.test_flow import NASA_TLX, advance, label, make_study_participant, shift_clock
from tests.conftest import Study, make_study

API_DOCS = Path(__file__).resolve().parents[2] / "docs" / "api.md"


def error(response, status: int) -> dict:  # type: ignore[no-untyped-def]
    """The error body of `response`, which must have `status`; it always holds detail and code."""
    assert response.status_code == status, (response.status_code, response.text)
    body = response.json()
    assert body["detail"] and body["code"] in set(ErrorCode), body
    return body


def code(response, status: int) -> str:  # type: ignore[no-untyped-def]
    return error(response, status)["code"]


def new_id() -> str:
    return uuid.uuid4().hex


def test_framework_errors_carry_codes_too(client: TestClient, study: Study) -> None:
    api = f"/api/participant/{study.token}"
    # FastAPI's own validation: its list of problems stays the detail.
    body = error(client.post(f"{api}/labels", json={"id": new_id(), "rating": 1}), 422)
    assert body["code"] == "validation_error"
    assert isinstance(body["detail"], list) and body["detail"][0]["loc"] == ["body", "query_id"]
    assert code(client.get("/no/such/page"), 404) == "not_found"
    assert code(client.put(f"{api}/next"), 405) == "method_not_allowed"
    big = '{"id": "%s", "query_id": 1, "rating": 1, "pad": "%s"}' % (new_id(), "x" * 300_000)
    assert code(client.post(f"{api}/labels", content=big, headers={"content-type": "application/json"}), 413) \
        == "body_too_large"
    assert code(client.get("/api/researcher/experiments"), 401) == "login_required"


def test_researcher_api_errors_carry_codes(researcher_client: TestClient) -> None:
    api = "/api/researcher/experiments"
    assert code(researcher_client.get(f"{api}/12345/participants"), 404) == "not_found"
    assert code(researcher_client.get(f"{api}/99999999999999999999999/participants"), 422) == "out_of_range"


def test_labelling_errors_name_what_went_wrong(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    api = f"/api/participant/{study.token}"
    assert code(client.get("/api/participant/nope/next"), 404) == "participant_not_found"
    assert code(client.delete(f"{api}/labels/last"), 404) == "nothing_to_undo"
    assert code(client.delete(f"{api}/labels/{new_id()}"), 404) == "label_not_found"
    assert code(client.post(f"{api}/labels", json={"id": new_id(), "query_id": 10**6, "rating": 1}), 404) \
        == "query_not_found"

    query_id = client.get(f"{api}/next").json()["query_id"]
    other = client.get(f"/api/participant/{study.other_token}/next").json()["query_id"]
    r = client.post(f"{api}/labels", json={"id": new_id(), "query_id": other, "rating": 1})
    assert code(r, 409) == "query_not_served"
    r = client.post(f"{api}/labels", json={"id": new_id(), "query_id": query_id, "rating": 7})
    assert code(r, 422) == "validation_error"
    label_id = new_id()
    assert client.post(f"{api}/labels", json={"id": label_id, "query_id": query_id, "rating": 1}).status_code == 201
    r = client.post(f"{api}/labels", json={"id": label_id, "query_id": query_id, "rating": 2})
    assert code(r, 409) == "label_id_reused"
    r = client.post(f"{api}/labels", json={"id": new_id(), "query_id": query_id, "rating": 2})
    assert code(r, 409) == "query_answered"
    second = client.get(f"{api}/next").json()["query_id"]
    assert client.post(f"{api}/labels", json={"id": new_id(), "query_id": second, "rating": 0}).status_code == 201
    assert code(client.delete(f"{api}/labels/{label_id}"), 409) == "not_last_label"

    # The condition's time runs out: every labelling request says so.
    with session_factory() as session:
        for assignment in session.scalars(select(Assignment)):
            assignment.ends_at = utcnow() - timedelta(seconds=1)
        session.commit()
    assert code(client.get(f"{api}/next"), 409) == "time_up"
    r = client.post(f"{api}/labels", json={"id": new_id(), "query_id": query_id, "rating": 1})
    assert code(r, 409) == "time_up"
    assert code(client.delete(f"{api}/labels/last"), 409) == "time_up"


def test_a_condition_not_started_yet_says_so(
    client: TestClient, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    study = make_study(session_factory, condition=RatingCondition(n_classes=2), segment=real_segment, clip=real_clip)
    with session_factory() as session:
        participant = session.scalars(select(Participant).where(Participant.token == study.token)).one()
        participant.assignments[0].started_at = None  # the link was never opened
        session.commit()
    assert code(client.get(f"/api/participant/{study.token}/next"), 409) == "condition_not_started"


def test_study_flow_errors_name_what_went_wrong(
    client: TestClient, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    token = make_study_participant(session_factory, real_segment, real_clip)
    api = f"/api/participant/{token}"
    assert code(advance(client, token, 0), 409) == "consent_required"
    assert code(client.post(f"{api}/consent", json={"from_stage": 0, "consent": False}), 422) == "consent_required"
    assert code(client.get(f"{api}/next"), 409) == "no_labelling_stage"
    assert client.post(f"{api}/consent", json={"from_stage": 0, "consent": True}).status_code == 200
    assert code(client.post(f"{api}/consent", json={"from_stage": 3, "consent": True}), 409) == "stage_mismatch"
    assert code(advance(client, token, 5), 409) == "stage_mismatch"

    assert advance(client, token, 1).json()["kind"] == "practice"
    label(client, token, {"rating": 1})
    assert code(client.get(f"{api}/next"), 409) == "practice_finished"
    assert advance(client, token, 2).json()["kind"] == "condition"
    assert code(advance(client, token, 3), 409) == "condition_running"
    shift_clock(session_factory, token, 31)
    assert advance(client, token, 3).json()["kind"] == "questionnaire"
    assert code(advance(client, token, 4), 409) == "questionnaire_required"

    # A refused questionnaire says, item by item, which answer is missing and which is wrong.
    r = client.post(f"{api}/questionnaire", json={"from_stage": 4, "answers": {**NASA_TLX, "effort": 99,
                                                                               "mental_demand": None}})
    body = error(r, 422)
    assert body["code"] == "invalid_answers"
    assert {k: v["code"] for k, v in body["fields"].items()} == {"mental_demand": "answer_required",
                                                                  "effort": "answer_invalid"}
    assert body["fields"]["effort"]["message"] == "choose a whole number from 1 to 21"
    assert client.post(f"{api}/questionnaire", json={"from_stage": 4, "answers": NASA_TLX}).json()["kind"] == "break"
    assert code(advance(client, token, 5), 409) == "break_not_over"


def test_the_api_docs_document_exactly_the_codes_there_are() -> None:
    text = API_DOCS.read_text(encoding="utf-8")
    section = text[text.index("## Error codes"):]
    end = section.find("\n## ")
    section = section if end < 0 else section[:end]
    documented = set(re.findall(r"^\| `([a-z_]+)` \|", section, flags=re.MULTILINE))
    assert documented == {c.value for c in ErrorCode}
