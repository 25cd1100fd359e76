"""Self-enrolment through an experiment's link: arriving, coming back, the cap, declining, codes."""

from __future__ import annotations

import csv
import io
import random
import re
import threading
from collections import Counter
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.enrolment import service as enrolment
from app.errors import Conflict, Invalid
from app.experiments import balancing
from app.experiments.service import set_archived
from app.export import tables
from app.models import EnrolmentLink, Experiment, Participant, Run, RunStatus, utcnow
from app.participants.flow import stages_of
from tests.app.conftest import page_csrf

PROLIFIC = {"PROLIFIC_PID": "5f1e2d3c4b5a69788796a5b4", "STUDY_ID": "60aa11bb22cc33dd44ee55ff", "SESSION_ID": "s1"}


def make_experiment(session_factory: sessionmaker[Session], **fields: Any) -> int:
    with session_factory() as session:
        experiment = Experiment(
            name="crowd study", env_id="HalfCheetah-v5", env_kwargs={}, flow="study",
            conditions=dump_conditions([RatingCondition(n_classes=2), PreferenceCondition()]), **fields,
        )  # fmt: skip
        session.add(experiment)
        session.commit()
        return experiment.id


def open_link(session_factory: sessionmaker[Session], experiment_id: int, **settings: Any) -> EnrolmentLink:
    data = {
        "cap": 10, "parameters": "PROLIFIC_PID, STUDY_ID, SESSION_ID",
        "completion_url": "https://app.prolific.com/submissions/complete?cc={code}",
        "completion_code": "C1A2B3", "declined_code": "NOCONSENT", **settings,
    }  # fmt: skip
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        assert experiment is not None
        return enrolment.open_link(session, experiment=experiment, data=enrolment.parse_link(data), now=utcnow())


def participants(session_factory: sessionmaker[Session], experiment_id: int) -> list[Participant]:
    with session_factory() as session:
        return list(
            session.scalars(select(Participant).where(Participant.experiment_id == experiment_id).order_by(Participant.id))
        )


def places_taken(session_factory: sessionmaker[Session], experiment_id: int) -> int:
    with session_factory() as session:
        return session.scalar(select(EnrolmentLink.enrolled).where(EnrolmentLink.experiment_id == experiment_id)) or 0


def arrive(client: TestClient, slug: str, **params: str) -> httpx.Response:
    return client.get(f"/join/{slug}", params=params, follow_redirects=False)


def token_of(response: httpx.Response) -> str:
    assert response.status_code == 303, response.text
    location = response.headers["location"]
    assert location.startswith("/p/")
    return location.removeprefix("/p/")


# --- arriving and coming back ------------------------------------------------------------------


def test_arriving_makes_a_participant_with_the_platforms_parameters(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    assert len(link.slug) >= 22  # 128 random bits

    token = token_of(arrive(client, link.slug, **PROLIFIC, utm_source="mail"))
    (participant,) = participants(session_factory, experiment_id)
    assert participant.token == token
    assert participant.external_id == PROLIFIC["PROLIFIC_PID"]
    assert participant.url_params == PROLIFIC  # only the listed names are kept
    with session_factory() as session:
        assert len(session.get(Participant, participant.id).assignments) == 2  # type: ignore[union-attr]
    page = client.get(f"/p/{token}")
    assert page.status_code == 200 and 'id="consent-form"' in page.text and 'id="decline"' in page.text
    assert places_taken(session_factory, experiment_id) == 1


def test_the_same_id_returns_to_its_own_session(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id, cap=1)
    first = token_of(arrive(client, link.slug, **PROLIFIC))
    # Another tab, a second device (a new session id), and after the link is full and closed.
    assert token_of(arrive(client, link.slug, **{**PROLIFIC, "SESSION_ID": "s2"})) == first
    with session_factory() as session:
        enrolment.set_open(session, experiment=session.get(Experiment, experiment_id), is_open=False, now=utcnow())  # type: ignore[arg-type]
    assert token_of(arrive(client, link.slug, **PROLIFIC)) == first
    assert len(participants(session_factory, experiment_id)) == 1
    assert participants(session_factory, experiment_id)[0].url_params["SESSION_ID"] == "s1"  # the first arrival's


def test_arrivals_get_the_balanced_designs_orders(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    with session_factory() as session:  # one added by hand counts in the same balance
        experiment = session.get(Experiment, experiment_id)
        balancing.add_participants(session, experiment=experiment, n=1, rng=random.Random(0))  # type: ignore[arg-type]
    for i in range(5):
        token_of(arrive(client, link.slug, PROLIFIC_PID=f"pid{i}"))
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        counts = balancing.order_counts(session, experiment=experiment)  # type: ignore[arg-type]
        assert sorted(counts.values()) == [3, 3]
        runs = session.scalars(select(Run).where(Run.experiment_id == experiment_id)).all()
        assert len(runs) == 12 and {r.status for r in runs} == {RunStatus.waiting.value}


@pytest.mark.parametrize(
    ("params", "status", "title"),
    [
        ({"STUDY_ID": "x"}, 422, "This link is incomplete"),  # no PROLIFIC_PID
        ({"PROLIFIC_PID": "  "}, 422, "This link is incomplete"),
        ({"PROLIFIC_PID": "<script>"}, 422, "This link is incomplete"),
        ({"PROLIFIC_PID": "x" * 201}, 422, "This link is incomplete"),
    ],
)
def test_an_arrival_without_a_usable_id_is_refused_and_stores_nothing(
    client: TestClient, session_factory: sessionmaker[Session], params: dict[str, str], status: int, title: str
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    response = arrive(client, link.slug, **params)
    assert response.status_code == status and title in response.text
    assert "PROLIFIC_PID" in response.text
    assert participants(session_factory, experiment_id) == [] and places_taken(session_factory, experiment_id) == 0


def test_unknown_closed_and_full_links(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    experiment_id = make_experiment(session_factory)
    assert arrive(client, "no-such-link", **PROLIFIC).status_code == 404
    link = open_link(session_factory, experiment_id, cap=2)
    token_of(arrive(client, link.slug, PROLIFIC_PID="a"))
    token_of(arrive(client, link.slug, PROLIFIC_PID="b"))
    full = arrive(client, link.slug, PROLIFIC_PID="c")
    assert full.status_code == 409 and "This study is full" in full.text
    assert full.headers["cache-control"] == "no-store"
    with session_factory() as session:
        enrolment.set_open(session, experiment=session.get(Experiment, experiment_id), is_open=False, now=utcnow())  # type: ignore[arg-type]
    closed = arrive(client, link.slug, PROLIFIC_PID="d")
    assert closed.status_code == 410 and "This study is closed" in closed.text
    assert [p.external_id for p in participants(session_factory, experiment_id)] == ["a", "b"]
    assert places_taken(session_factory, experiment_id) == 2


def test_an_archived_experiment_takes_nobody_new(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    with session_factory() as session:
        set_archived(session, experiment=session.get(Experiment, experiment_id), archived=True)  # type: ignore[arg-type]
    assert arrive(client, link.slug, **PROLIFIC).status_code == 410
    assert participants(session_factory, experiment_id) == []


# --- the cap and races, against the real server --------------------------------------------------


def _arrive_together(base_url: str, slug: str, ids: list[str]) -> list[httpx.Response]:
    """One thread per arrival, all released at once."""
    barrier = threading.Barrier(len(ids))
    responses: list[httpx.Response | None] = [None] * len(ids)

    def one(i: int) -> None:
        with httpx.Client(base_url=base_url, timeout=60) as http:
            barrier.wait()
            responses[i] = http.get(f"/join/{slug}", params={"PROLIFIC_PID": ids[i]}, follow_redirects=False)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(ids))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert all(r is not None for r in responses)
    return [r for r in responses if r is not None]


def test_the_cap_holds_under_20_concurrent_arrivals(live_server: str, session_factory: sessionmaker[Session]) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id, cap=7)
    responses = _arrive_together(live_server, link.slug, [f"worker{i:02d}" for i in range(20)])
    statuses = Counter(r.status_code for r in responses)
    assert statuses == {303: 7, 409: 13}, statuses
    assert all("This study is full" in r.text for r in responses if r.status_code == 409)
    admitted = participants(session_factory, experiment_id)
    assert len(admitted) == 7 and places_taken(session_factory, experiment_id) == 7
    assert {f"/p/{p.token}" for p in admitted} == {r.headers["location"] for r in responses if r.status_code == 303}
    with session_factory() as session:  # the arrivals took turns at the balanced design: 4 and 3
        experiment = session.get(Experiment, experiment_id)
        assert sorted(balancing.order_counts(session, experiment=experiment).values()) == [3, 4]  # type: ignore[arg-type]


def test_orders_are_balanced_among_those_who_take_part_as_they_arrive_together(
    live_server: str, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id, cap=20)

    def orders() -> Counter[tuple[int, ...]]:
        with session_factory() as session:
            experiment = session.get(Experiment, experiment_id)
            return balancing.order_counts(session, experiment=experiment)  # type: ignore[arg-type]

    first = _arrive_together(live_server, link.slug, [f"first{i}" for i in range(8)])
    assert all(r.status_code == 303 for r in first)
    assert sorted(orders().values()) == [4, 4]  # eight at once: four of each, none counted twice
    # The four rating-first arrivals decline: their places in the balance go to the next arrivals.
    with session_factory() as session:
        people = session.scalars(select(Participant).where(Participant.experiment_id == experiment_id)).all()
        rating_first = [p.id for p in people if min(p.assignments, key=lambda a: a.position).run.feedback_kind == "rating"]
    assert len(rating_first) == 4
    for participant_id in rating_first:
        with session_factory() as session:
            enrolment.decline(session, participant=session.get(Participant, participant_id), from_stage=0, now=utcnow())  # type: ignore[arg-type]
    one_order = (0, 1)  # rating (condition 0) first
    assert sorted(orders().values()) == [4] and one_order not in orders()
    second = _arrive_together(live_server, link.slug, [f"second{i}" for i in range(4)])
    assert all(r.status_code == 303 for r in second)
    assert orders() == Counter({(0, 1): 4, (1, 0): 4})  # all four took the decliners' order


def test_20_concurrent_arrivals_with_one_id_make_one_participant(
    live_server: str, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id, cap=5)
    responses = _arrive_together(live_server, link.slug, ["same-person"] * 20)
    assert {r.status_code for r in responses} == {303}
    (participant,) = participants(session_factory, experiment_id)
    assert {r.headers["location"] for r in responses} == {f"/p/{participant.token}"}
    assert places_taken(session_factory, experiment_id) == 1
    with session_factory() as session:
        assert session.scalar(select(func.count(Run.id)).where(Run.experiment_id == experiment_id)) == 2


# --- declining, and the codes at the end -------------------------------------------------------


def test_declining_consent_ends_with_the_declined_code_and_frees_the_place(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id, cap=1)
    token = token_of(arrive(client, link.slug, **PROLIFIC))
    assert client.post(f"/api/participant/{token}/start").status_code == 200  # the page opened: runs queued
    with session_factory() as session:
        assert set(session.scalars(select(Run.status).where(Run.experiment_id == experiment_id))) == {"queued"}
    response = client.post(f"/p/{token}/decline", data={"from_stage": "0"}, follow_redirects=False)
    assert response.status_code == 303 and response.headers["location"] == f"/p/{token}"
    assert client.post(f"/api/participant/{token}/start").status_code == 200  # a late start queues nothing
    page = client.get(f"/p/{token}")
    assert "You chose not to take part" in page.text and "NOCONSENT" in page.text
    assert "study-step" not in page.text  # they skipped the steps: no "Step 11 of 11"
    assert "Your code:" in page.text and "completion code" not in page.text
    url = "https://app.prolific.com/submissions/complete?cc=NOCONSENT"
    assert f'content="{enrolment.REDIRECT_S};url={url}"' in page.text and f'href="{url}"' in page.text
    (participant,) = participants(session_factory, experiment_id)
    assert participant.declined_at is not None
    with session_factory() as session:
        assert participant.stage_index == stages_of(session, session.get(Participant, participant.id))[-1].index  # type: ignore[arg-type]
        statuses = session.scalars(select(Run.status).where(Run.experiment_id == experiment_id)).all()
        assert set(statuses) == {RunStatus.waiting.value}  # nobody will label them: not trained
    assert places_taken(session_factory, experiment_id) == 0
    # A retry changes nothing; the freed place goes to the next person.
    assert client.post(f"/p/{token}/decline", data={"from_stage": "0"}, follow_redirects=False).status_code == 303
    assert places_taken(session_factory, experiment_id) == 0
    token_of(arrive(client, link.slug, PROLIFIC_PID="next-person"))
    # Coming back after declining shows the same ending, not a new session.
    assert token_of(arrive(client, link.slug, **PROLIFIC)) == token


def test_declining_is_only_possible_at_consent(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    token = token_of(arrive(client, link.slug, **PROLIFIC))
    with session_factory() as session:
        participant = session.scalar(select(Participant).where(Participant.token == token))
        assert participant is not None
        participant.stage_index = 1
        session.commit()
    response = client.post(f"/p/{token}/decline", data={"from_stage": "1"}, follow_redirects=False)
    assert response.status_code == 409
    assert participants(session_factory, experiment_id)[0].declined_at is None
    assert client.post(f"/p/{token}/decline", data={"from_stage": "x"}).status_code == 422


def _decline_state(session_factory: sessionmaker[Session], experiment_id: int) -> tuple:
    """What a decline would change: each participant's ending and stage, the runs, the link's places."""
    with session_factory() as session:
        people = session.scalars(select(Participant).where(Participant.experiment_id == experiment_id)
                                 .order_by(Participant.id)).all()  # fmt: skip
        runs = session.scalars(select(Run).where(Run.experiment_id == experiment_id).order_by(Run.id)).all()
        return (
            [(p.declined_at, p.stage_index, p.stage_started_at, p.code_kind, p.code_shown) for p in people],
            [r.status for r in runs],
            session.scalar(select(EnrolmentLink.enrolled).where(EnrolmentLink.experiment_id == experiment_id)),
            balancing.order_counts(session, experiment=session.get(Experiment, experiment_id)),  # type: ignore[arg-type]
        )


def test_a_participant_added_by_hand_cannot_decline_and_nothing_changes(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    """Declining is offered to who came through the link (the platform's code, the link's place);
    one added by hand has no button for it, and the endpoint refuses them too: 409
    decline_not_offered, nothing changed; their consent page is as it was."""
    experiment_id = make_experiment(session_factory)
    open_link(session_factory, experiment_id)
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        (participant,) = balancing.add_participants(session, experiment=experiment, n=1, rng=random.Random(0))  # type: ignore[arg-type]
        token = participant.token
    assert client.post(f"/api/participant/{token}/start").status_code == 200  # their page opened: runs queued
    before = _decline_state(session_factory, experiment_id)
    refused = client.post(f"/p/{token}/decline", data={"from_stage": "0"}, follow_redirects=False)
    assert refused.status_code == 409 and refused.json()["code"] == "decline_not_offered", refused.text
    assert "enrolment link" in refused.json()["detail"]
    assert _decline_state(session_factory, experiment_id) == before
    page = client.get(f"/p/{token}").text
    assert 'id="consent-form"' in page and 'id="decline"' not in page
    with session_factory() as session, pytest.raises(Conflict) as direct:
        enrolment.decline(session, participant=session.get(Participant, participant.id), from_stage=0, now=utcnow())  # type: ignore[arg-type]
    assert direct.value.code == "decline_not_offered"
    assert _decline_state(session_factory, experiment_id) == before


@pytest.mark.parametrize("from_stage", ["\u00b2", "-1", "0.0", " 0", "1" * 5000, ""])
def test_a_decline_with_a_stage_that_is_not_an_index_is_a_422_and_changes_nothing(
    client: TestClient, session_factory: sessionmaker[Session], from_stage: str
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    token = token_of(arrive(client, link.slug, **PROLIFIC))
    before = _decline_state(session_factory, experiment_id)
    refused = client.post(f"/p/{token}/decline", data={"from_stage": from_stage}, follow_redirects=False)
    assert refused.status_code == 422 and refused.json()["code"] == "validation_error", refused.text
    assert _decline_state(session_factory, experiment_id) == before


def test_the_thanks_page_shows_the_completion_code_and_redirects(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    token = token_of(arrive(client, link.slug, **PROLIFIC))
    with session_factory() as session:
        participant = session.scalar(select(Participant).where(Participant.token == token))
        assert participant is not None
        participant.stage_index = stages_of(session, participant)[-1].index
        session.commit()
    page = client.get(f"/p/{token}")
    assert re.search(r'id="completion-code"[^>]*>C1A2B3<', page.text)
    url = "https://app.prolific.com/submissions/complete?cc=C1A2B3"
    assert f'<meta http-equiv="refresh" content="{enrolment.REDIRECT_S};url={url}">' in page.text


def test_a_participant_added_by_hand_sees_no_codes(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    experiment_id = make_experiment(session_factory)
    open_link(session_factory, experiment_id)
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        (participant,) = balancing.add_participants(session, experiment=experiment, n=1, rng=random.Random(0))  # type: ignore[arg-type]
        token = participant.token
    assert 'id="decline"' not in client.get(f"/p/{token}").text
    with session_factory() as session:
        participant = session.scalar(select(Participant).where(Participant.token == token))
        participant.stage_index = stages_of(session, participant)[-1].index  # type: ignore[union-attr]
        session.commit()
    page = client.get(f"/p/{token}").text
    assert "completion-code" not in page and "http-equiv" not in page


def test_completion_url() -> None:
    prolific = "https://app.prolific.com/submissions/complete?cc={code}"
    assert enrolment.completion_url(prolific, "AB 12") == "https://app.prolific.com/submissions/complete?cc=AB%2012"
    assert enrolment.completion_url(prolific, "") is None  # no code for this ending: no redirect
    assert enrolment.completion_url("https://example.org/done", "X") == "https://example.org/done"
    assert enrolment.completion_url(None, "X") is None


# --- the researcher's settings ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("cap", "0", "Participants at most"),
        ("cap", "", "Participants at most"),
        ("parameters", "", "URL parameters"),
        ("parameters", "PROLIFIC PID", "not a parameter name"),
        ("parameters", "a, a", "each parameter name once"),
        ("completion_url", "javascript:alert(1)", "Completion URL"),
        ("completion_code", "", "give the completion code"),
        ("completion_code", "<b>", "Completion code"),
    ],
)
def test_bad_link_settings_are_refused(field: str, value: str, message: str) -> None:
    data = {"cap": "5", "parameters": "PROLIFIC_PID", "completion_url": enrolment.PROLIFIC_COMPLETION_URL,
            "completion_code": "C1", "declined_code": "", field: value}  # fmt: skip
    with pytest.raises(Invalid, match=message):
        enrolment.parse_link(data)


def test_mturk_parameters_and_no_redirect() -> None:
    data = enrolment.parse_link({"cap": "3", "parameters": "workerId,assignmentId,hitId", "completion_url": ""})
    assert data.parameters == ["workerId", "assignmentId", "hitId"] and data.completion_url is None


def test_parameters_are_fixed_once_someone_enrolled(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    open_link(session_factory, experiment_id, parameters="PROLIFIC_PID")  # nobody yet: may change
    token_of(arrive(client, link.slug, **PROLIFIC))
    open_link(session_factory, experiment_id, parameters="PROLIFIC_PID", cap=50)  # the same names: fine
    with pytest.raises(Conflict, match="can no longer change"):
        open_link(session_factory, experiment_id, parameters="PROLIFIC_PID, STUDY_ID")


def test_the_researcher_opens_and_closes_the_link_on_the_experiment_page(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    page = researcher_client.get(f"/experiments/{experiment_id}")
    assert 'id="enrolment-form"' in page.text and "PROLIFIC_PID, STUDY_ID, SESSION_ID" in page.text
    form = {"cap": "30", "parameters": "PROLIFIC_PID, STUDY_ID, SESSION_ID",
            "completion_url": enrolment.PROLIFIC_COMPLETION_URL, "completion_code": "C0DE", "declined_code": "NO"}  # fmt: skip
    csrf = page_csrf(researcher_client, f"/experiments/{experiment_id}")
    bad = researcher_client.post(f"/experiments/{experiment_id}/enrolment", data={**form, "cap": "-1", "csrf_token": csrf})
    assert bad.status_code == 422 and "Participants at most" in bad.text
    with session_factory() as session:
        assert enrolment.get_link(session, experiment_id=experiment_id) is None
    response = researcher_client.post(
        f"/experiments/{experiment_id}/enrolment", data={**form, "csrf_token": csrf}, follow_redirects=False
    )
    assert response.status_code == 303
    page = researcher_client.get(response.headers["location"])
    with session_factory() as session:
        link = enrolment.get_link(session, experiment_id=experiment_id)
        assert link is not None and link.is_open and link.cap == 30 and link.completion_code == "C0DE"
    assert f"/join/{link.slug}" in page.text and "The enrolment link is open" in page.text
    response = researcher_client.post(
        f"/experiments/{experiment_id}/enrolment/close", data={"csrf_token": csrf}, follow_redirects=False
    )
    assert response.status_code == 303
    with session_factory() as session:
        assert enrolment.get_link(session, experiment_id=experiment_id).is_open is False  # type: ignore[union-attr]
    # Without the CSRF token nothing changes.
    assert researcher_client.post(f"/experiments/{experiment_id}/enrolment/reopen", data={}).status_code == 403
    with session_factory() as session:
        assert enrolment.get_link(session, experiment_id=experiment_id).is_open is False  # type: ignore[union-attr]


# --- the exports --------------------------------------------------------------------------------------


def test_every_per_participant_export_carries_the_platforms_parameters(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    token_of(arrive(client, link.slug, **PROLIFIC))
    token_of(arrive(client, link.slug, PROLIFIC_PID="-2+3"))  # a spreadsheet would run it: escaped
    with session_factory() as session:
        balancing.add_participants(session, experiment=session.get(Experiment, experiment_id), n=1, rng=random.Random(0))  # type: ignore[arg-type]
    for table in ("sessions", "consistency"):
        with session_factory() as session:
            text = b"".join(tables.iter_csv(session, experiment_id=experiment_id, table=table)).decode()
        rows = list(csv.DictReader(io.StringIO(text)))
        header = text.splitlines()[0].split(",")
        assert header[-5:] == ["external_id", "declined_at", "url_PROLIFIC_PID", "url_STUDY_ID", "url_SESSION_ID"]
        by_id = {r["external_id"]: r for r in rows}
        first = by_id[PROLIFIC["PROLIFIC_PID"]]
        assert (first["url_PROLIFIC_PID"], first["url_STUDY_ID"], first["url_SESSION_ID"]) == tuple(PROLIFIC.values())
        assert by_id["'-2+3"]["url_STUDY_ID"] == ""
        assert by_id[""]["url_PROLIFIC_PID"] == ""  # added by hand
        assert len(rows) == (3 if table == "sessions" else 6)  # consistency: a row per condition
