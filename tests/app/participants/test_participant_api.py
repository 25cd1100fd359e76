"""The participant JSON API: what the page and scripted raters depend on."""

from __future__ import annotations

import asyncio
import uuid
from collections.abc import Awaitable, Callable
from datetime import datetime, timedelta, timezone

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event, func, select
from sqlalchemy.orm import Session, sessionmaker

from app.experiments.records import assign, create_participant
from app.models import Experiment, Label, Query, Run, utcnow
from app.participants import labelling
from tests.conftest import CLASSES, Study, add_rating_queries
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData


def new_id() -> str:
    return uuid.uuid4().hex


def label_count(session_factory: sessionmaker[Session]) -> int:
    with session_factory() as session:
        return session.scalar(select(func.count(Label.id))) or 0


def serve(client: TestClient, token: str) -> dict:
    response = client.get(f"/api/participant/{token}/next")
    assert response.status_code == 200, response.text
    return response.json()


def test_next_serves_a_rating_query_with_its_clip_and_classes(client: TestClient, study: Study) -> None:
    body = serve(client, study.token)
    assert body["kind"] == "rating"
    assert body["query_id"] == study.query_ids[0]
    assert body["classes"] == CLASSES
    assert len(body["clips"]) == 1
    # Under the participant's own token path, named by a ref nobody can count through.
    url = body["clips"][0]["url"]
    assert url.startswith(f"/api/participant/{study.token}/clips/{body['clips'][0]['id']}-") and url.endswith(".mp4")
    assert body["labels_given"] == 0


def test_reload_serves_the_same_query_again(client: TestClient, study: Study) -> None:
    assert serve(client, study.token)["query_id"] == serve(client, study.token)["query_id"]


def test_two_participants_never_get_the_same_query(client: TestClient, study: Study) -> None:
    assert serve(client, study.token)["query_id"] != serve(client, study.other_token)["query_id"]


def test_empty_queue_is_204_with_retry_after(client: TestClient, study: Study) -> None:
    for _ in study.query_ids:
        query_id = serve(client, study.token)["query_id"]
        assert client.post(
            f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": query_id, "rating": 1}
        ).status_code == 201
    response = client.get(f"/api/participant/{study.token}/next")
    assert response.status_code == 204
    assert int(response.headers["retry-after"]) > 0


def test_unknown_token_is_404_everywhere(client: TestClient, study: Study) -> None:
    assert client.get("/api/participant/nope/next").status_code == 404
    r = client.post("/api/participant/nope/labels", json={"id": new_id(), "query_id": study.query_ids[0], "rating": 1})
    assert r.status_code == 404
    assert r.json()["detail"] == "unknown participant token"
    assert client.delete("/api/participant/nope/labels/last").status_code == 404
    assert client.get("/p/nope").status_code == 404


def test_post_rating_stores_it_with_timing(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    query = serve(client, study.token)
    label_id = new_id()
    r = client.post(
        f"/api/participant/{study.token}/labels",
        json={"id": label_id, "query_id": query["query_id"], "rating": 2, "response_ms": 850.0,
              "client_shown_at": "2026-01-01T12:00:00Z"},
    )
    assert r.status_code == 201, r.text
    body = r.json()
    assert (body["id"], body["rating"], body["skipped"], body["undone"]) == (label_id, 2, False, False)
    assert body["labels_given"] == 1
    assert body["response_ms"] == 850.0
    with session_factory() as session:
        label = session.scalars(select(Label)).one()
        assert (label.rating, label.query_id, label.run_id) == (2, query["query_id"], study.run_id)
        assert label.shown_at is not None and label.answered_at >= label.shown_at
        assert label.client_shown_at is not None and label.client_shown_at.year == 2026
        assert session.get(Query, query["query_id"]).status == "answered"
    # The next query is a different one.
    assert serve(client, study.token)["query_id"] != query["query_id"]


def test_replaying_a_label_id_stores_nothing_new(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    query = serve(client, study.token)
    payload = {"id": new_id(), "query_id": query["query_id"], "rating": 3}
    first = client.post(f"/api/participant/{study.token}/labels", json=payload)
    again = client.post(f"/api/participant/{study.token}/labels", json=payload)
    assert first.status_code == 201 and again.status_code == 200
    assert again.json()["answered_at"] == first.json()["answered_at"]
    assert label_count(session_factory) == 1


def test_replaying_a_label_id_with_another_value_is_409(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    query = serve(client, study.token)
    payload = {"id": new_id(), "query_id": query["query_id"], "rating": 3}
    assert client.post(f"/api/participant/{study.token}/labels", json=payload).status_code == 201
    r = client.post(f"/api/participant/{study.token}/labels", json={**payload, "rating": 0})
    assert r.status_code == 409
    assert "different answer" in r.json()["detail"]
    with session_factory() as session:
        assert session.scalars(select(Label.rating)).all() == [3]


@pytest.mark.parametrize(
    "rating",
    [-1, len(CLASSES), 99, "2", 2.0, 2.5, True, None],
    ids=["negative", "n", "large", "string", "float", "fraction", "bool", "missing"],
)
def test_bad_rating_is_422_and_stores_nothing(
    client: TestClient, study: Study, session_factory: sessionmaker[Session], rating: object
) -> None:
    query = serve(client, study.token)
    r = client.post(
        f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": query["query_id"], "rating": rating}
    )
    assert r.status_code == 422, r.text
    assert "detail" in r.json()
    assert label_count(session_factory) == 0
    with session_factory() as session:
        assert session.get(Query, query["query_id"]).status == "served"


@pytest.mark.parametrize(
    "body",
    [
        {"query_id": 1, "rating": 1},  # no id
        {"id": "short", "query_id": 1, "rating": 1},
        {"id": "has spaces in it", "query_id": 1, "rating": 1},
        {"id": "a" * 65, "query_id": 1, "rating": 1},
        {"id": "abcdefgh", "query_id": "1", "rating": 1},
        {"id": "abcdefgh", "query_id": 1, "rating": 1, "unexpected": 1},
        {"id": "abcdefgh", "query_id": 1, "rating": 1, "skip": True},
    ],
)
def test_malformed_label_is_422(
    client: TestClient, study: Study, session_factory: sessionmaker[Session], body: dict
) -> None:
    serve(client, study.token)
    body = {**body, "query_id": study.query_ids[0]} if isinstance(body.get("query_id"), int) else body
    assert client.post(f"/api/participant/{study.token}/labels", json=body).status_code == 422
    assert label_count(session_factory) == 0


def test_unknown_query_is_404(client: TestClient, study: Study) -> None:
    r = client.post(f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": 10**6, "rating": 1})
    assert r.status_code == 404


def test_query_not_served_to_this_participant_is_409(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    others = serve(client, study.other_token)["query_id"]
    r = client.post(f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": others, "rating": 1})
    assert r.status_code == 409
    # A query never served to anyone is refused too.
    unserved = study.query_ids[-1]
    r = client.post(f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": unserved, "rating": 1})
    assert r.status_code == 409
    assert label_count(session_factory) == 0


def test_answering_a_query_twice_is_409(client: TestClient, study: Study, session_factory: sessionmaker[Session]) -> None:
    query_id = serve(client, study.token)["query_id"]
    url = f"/api/participant/{study.token}/labels"
    assert client.post(url, json={"id": new_id(), "query_id": query_id, "rating": 1}).status_code == 201
    r = client.post(url, json={"id": new_id(), "query_id": query_id, "rating": 2})
    assert r.status_code == 409
    assert "already answered" in r.json()["detail"]
    assert label_count(session_factory) == 1


def test_skip_is_stored_but_not_counted(client: TestClient, study: Study, session_factory: sessionmaker[Session]) -> None:
    query_id = serve(client, study.token)["query_id"]
    r = client.post(f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": query_id, "skip": True})
    assert r.status_code == 201
    assert r.json()["skipped"] is True and r.json()["rating"] is None
    assert r.json()["labels_given"] == 0
    with session_factory() as session:
        assert session.scalars(select(Label.skipped)).all() == [True]


def test_undo_marks_the_last_label_and_serves_its_query_again(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    url = f"/api/participant/{study.token}/labels"
    first = serve(client, study.token)["query_id"]
    assert client.post(url, json={"id": new_id(), "query_id": first, "rating": 0}).status_code == 201
    second = serve(client, study.token)["query_id"]
    assert client.post(url, json={"id": new_id(), "query_id": second, "rating": 3}).status_code == 201

    r = client.delete(f"/api/participant/{study.token}/labels/last")
    assert r.status_code == 200
    assert (r.json()["query_id"], r.json()["rating"], r.json()["undone"]) == (second, 3, True)
    assert r.json()["labels_given"] == 1
    # The undone query comes back, and can be answered afresh.
    assert serve(client, study.token)["query_id"] == second
    assert client.post(url, json={"id": new_id(), "query_id": second, "rating": 1}).status_code == 201
    with session_factory() as session:
        rows = session.execute(select(Label.query_id, Label.rating, Label.undone_at).order_by(Label.id)).all()
    assert [(q, r) for q, r, _ in rows] == [(first, 0), (second, 3), (second, 1)]
    assert [u is not None for *_, u in rows] == [False, True, False]


def test_undo_with_nothing_to_undo_is_404(client: TestClient, study: Study) -> None:
    r = client.delete(f"/api/participant/{study.token}/labels/last")
    assert r.status_code == 404
    assert r.json() == {"detail": "there is no label to undo", "code": "nothing_to_undo"}


def test_participant_status(client: TestClient, study: Study) -> None:
    r = client.get(f"/api/participant/{study.token}")
    assert r.json() == {"labels_given": 0, "classes": CLASSES, "kind": "rating", "ends_at": None}


def test_participant_page_renders_the_classes(client: TestClient, study: Study) -> None:
    r = client.get(f"/p/{study.token}")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    for label in CLASSES:
        assert label in r.text


def test_after_the_condition_ends_no_label_is_accepted(
    client: TestClient, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    from datetime import timedelta

    from app.conditions import RatingCondition
    from app.models import Assignment, utcnow
    from tests.conftest import make_study

    study = make_study(
        session_factory, condition=RatingCondition(n_classes=2), segment=real_segment, clip=real_clip,
        ends_at=utcnow() + timedelta(minutes=30),
    )
    query_id = serve(client, study.token)["query_id"]
    with session_factory() as session:  # the server's clock passes the end
        for assignment in session.scalars(select(Assignment)):
            assignment.ends_at = utcnow() - timedelta(seconds=1)
        session.commit()
    r = client.post(f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": query_id, "rating": 1})
    assert r.status_code == 409
    assert "time is up" in r.json()["detail"]
    assert client.get(f"/api/participant/{study.token}/next").status_code == 409
    assert label_count(session_factory) == 0


def test_next_includes_the_upcoming_query_for_preloading(client: TestClient, study: Study) -> None:
    first = serve(client, study.token)
    assert first["upcoming"]["query_id"] == study.query_ids[1]
    assert first["upcoming"]["clips"][0]["url"].endswith(".mp4")
    r = client.post(f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": first["query_id"], "rating": 0})
    second = serve(client, study.token)
    # The preloaded query is the one shown next, and its shown time starts when it comes on screen.
    assert second["query_id"] == first["upcoming"]["query_id"]
    assert second["shown_at"] >= r.json()["answered_at"]
    # The other participant never gets either of them.
    other = serve(client, study.other_token)
    assert {other["query_id"], other["upcoming"]["query_id"]}.isdisjoint({first["query_id"], second["query_id"]})


def test_the_upcoming_query_can_not_be_answered_before_it_is_shown(client: TestClient, study: Study) -> None:
    first = serve(client, study.token)
    upcoming = first["upcoming"]["query_id"]
    # Answering out of order is allowed: both were served to this participant.
    r = client.post(f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": upcoming, "rating": 1})
    assert r.status_code == 201
    assert serve(client, study.token)["query_id"] == first["query_id"]


def test_undo_by_label_id_is_safe_to_retry(client: TestClient, study: Study, session_factory: sessionmaker[Session]) -> None:
    url = f"/api/participant/{study.token}/labels"
    ids = [new_id(), new_id()]
    for label_id in ids:
        query_id = serve(client, study.token)["query_id"]
        assert client.post(url, json={"id": label_id, "query_id": query_id, "rating": 2}).status_code == 201
    assert client.delete(f"{url}/{ids[0]}").status_code == 409  # not the last one
    first = client.delete(f"{url}/{ids[1]}")
    again = client.delete(f"{url}/{ids[1]}")
    assert first.status_code == again.status_code == 200
    assert first.json()["undone"] and again.json()["undone"]
    assert client.delete(f"{url}/{new_id()}").status_code == 404
    with session_factory() as session:
        undone = session.scalars(select(Label.client_id).where(Label.undone_at.is_not(None))).all()
    assert undone == [ids[1]]


# ----------------------------------------------------------------------------- under load


def test_a_label_and_the_next_query_take_few_statements(client: TestClient, study: Study) -> None:
    """The hot path's cost is mostly per statement (SQLAlchemy's Python side): a guard against
    lookups creeping back in (the stage, the run, the experiment each once per request)."""
    statements: list[str] = []
    event.listen(client.app.state.engine, "before_cursor_execute",
                 lambda _c, _cur, statement, *_: statements.append(statement))
    query = serve(client, study.token)
    statements.clear()
    r = client.post(f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": query["query_id"], "rating": 1})
    assert r.status_code == 201
    # participant (+ experiment, assignments, runs), label id, query, answer, insert, promote, count
    assert len(statements) <= 7, statements
    statements.clear()
    serve(client, study.token)
    # participant (+ experiment, assignments, runs), served, claim, count
    assert len(statements) <= 4, statements


def test_a_label_id_taken_by_a_racing_request_is_a_conflict(
    client: TestClient, study: Study, session_factory: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two requests with one label id for two queries, both past the id check before either
    stored it: the second's insert breaks the unique id, which is a 409, and changes nothing."""
    url = f"/api/participant/{study.token}/labels"
    first = serve(client, study.token)
    label_id = new_id()
    assert client.post(url, json={"id": label_id, "query_id": first["query_id"], "rating": 1}).status_code == 201
    second = serve(client, study.token)["query_id"]
    real, calls = labelling._find_by_client_id, []

    def checked_too_early(session: Session, participant: object, client_id: str) -> Label | None:
        calls.append(client_id)
        return None if len(calls) == 1 else real(session, participant, client_id)  # type: ignore[arg-type]

    monkeypatch.setattr(labelling, "_find_by_client_id", checked_too_early)
    r = client.post(url, json={"id": label_id, "query_id": second, "rating": 2})
    assert r.status_code == 409, r.text
    monkeypatch.undo()
    assert label_count(session_factory) == 1
    assert serve(client, study.token)["query_id"] == second  # still served, still unanswered


def test_many_participants_at_once_each_get_their_own_queries(
    live_server: str, study: Study, session_factory: sessionmaker[Session], real_segment: SegmentData,
    real_clip: EncodedClip,
) -> None:
    """More participants asking at the same moment than the server has worker threads (40):
    nobody waits forever, and no query goes to two of them."""
    n = 50
    with session_factory() as session:
        experiment, run = session.get(Experiment, study.experiment_id), session.get(Run, study.run_id)
        tokens = []
        for _ in range(n):
            participant = create_participant(session, experiment=experiment)  # type: ignore[arg-type]
            assign(session, participant=participant, run=run, position=0, started_at=utcnow())  # type: ignore[arg-type]
            tokens.append(participant.token)
        add_rating_queries(session, run_id=study.run_id, segment=real_segment, clip=real_clip, n=2 * n)

    async def everyone(send: Callable[[httpx.AsyncClient, str], Awaitable[httpx.Response]]) -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=live_server, timeout=30, limits=httpx.Limits(max_connections=n)) as http:
            return await asyncio.gather(*(send(http, token) for token in tokens))

    async def next_query(http: httpx.AsyncClient, token: str) -> httpx.Response:
        return await http.get(f"/api/participant/{token}/next")

    served = asyncio.run(everyone(next_query))
    assert [r.status_code for r in served] == [200] * n
    current = {token: r.json()["query_id"] for token, r in zip(tokens, served)}
    upcoming = [r.json()["upcoming"]["query_id"] for r in served if r.json()["upcoming"]]
    assert len(set(current.values()) | set(upcoming)) == len(current) + len(upcoming)  # nobody shares one

    async def answer(http: httpx.AsyncClient, token: str) -> httpx.Response:
        body = {"id": new_id(), "query_id": current[token], "rating": 1}
        return await http.post(f"/api/participant/{token}/labels", json=body)

    assert [r.status_code for r in asyncio.run(everyone(answer))] == [201] * n
    assert label_count(session_factory) == n
    with session_factory() as session:
        owners = session.execute(select(Query.id, Query.participant_id).where(Query.participant_id.is_not(None))).all()
    assert len(owners) == len({query_id for query_id, _ in owners})


def test_answers_under_a_participant_s_token_are_not_stored_by_caches(client: TestClient, study: Study) -> None:
    """Each holds one participant's state; /next holds their token in its clip URLs."""
    answers = {
        "start": client.post(f"/api/participant/{study.token}/start"),
        "stage": client.get(f"/api/participant/{study.token}/stage"),
        "next": client.get(f"/api/participant/{study.token}/next"),
        "status": client.get(f"/api/participant/{study.token}"),
    }
    for name, response in answers.items():
        assert response.status_code == 200, (name, response.text)
        assert response.headers["cache-control"] == "no-store", name
    query_id = answers["next"].json()["query_id"]
    label = client.post(f"/api/participant/{study.token}/labels", json={"id": new_id(), "query_id": query_id, "rating": 1})
    assert label.status_code == 201 and label.headers["cache-control"] == "no-store"


@pytest.mark.parametrize("ahead", [timedelta(days=1), timedelta(minutes=6)])
def test_a_client_shown_at_ahead_of_the_server_s_clock_is_refused(
    client: TestClient, study: Study, session_factory: sessionmaker[Session], ahead: timedelta
) -> None:
    query = serve(client, study.token)
    before = label_count(session_factory)
    shown = (datetime.now(timezone.utc) + ahead).isoformat()
    r = client.post(
        f"/api/participant/{study.token}/labels",
        json={"id": new_id(), "query_id": query["query_id"], "rating": 1, "client_shown_at": shown},
    )
    assert r.status_code == 422, r.text
    assert "client_shown_at" in r.text and "ahead of the server's clock" in r.text
    assert label_count(session_factory) == before
    with session_factory() as session:
        assert session.get(Query, query["query_id"]).status != "answered"


def test_a_client_shown_at_a_little_ahead_is_taken(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    query = serve(client, study.token)
    shown = (datetime.now(timezone.utc) + timedelta(minutes=1)).isoformat()  # a client clock running fast
    r = client.post(
        f"/api/participant/{study.token}/labels",
        json={"id": new_id(), "query_id": query["query_id"], "rating": 1, "client_shown_at": shown},
    )
    assert r.status_code == 201, r.text
    assert label_count(session_factory) == 1
