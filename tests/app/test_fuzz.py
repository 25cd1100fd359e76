"""Fuzz the whole JSON API from its own OpenAPI schema (schemathesis), on each database backend.

Every operation gets valid (positive) and invalid (negative) requests, some of them carrying a
real participant token, real query, clip, label, experiment and run ids, so that they get past
the first lookup into the code behind it. Researcher routes are fuzzed without a login (they
must answer 401) and with one. For every request:

- no 5xx;
- every error (4xx) is JSON with a `detail`;
- a rejected (4xx) request changes nothing: every mutable table is the same before and after;
- a 2xx JSON answer fits the response schema the API declares.

Below the fuzzer, the inputs it found (or could find only by luck) are pinned as plain tests.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import LargeBinary, func, select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.experiments.records import create_participant
from app.main import create_app
from app.models import Base, Clip, Experiment, Label, Participant, Query, SampleVideo
from app.settings import Settings
from tests.app.conftest import login, set_test_password
from tests.conftest import CLASSES, assign_conditions, make_study

import schemathesis
from hypothesis import HealthCheck, Phase, given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import response_schema_conformance

pytestmark = pytest.mark.slow

# Examples per operation and generation mode: 15 operations x 2 modes (x 2 for researcher
# routes, with and without login) stay well under a minute per backend.
MAX_EXAMPLES = 12
# ...and more where most of the code is: giving a label.
MORE_EXAMPLES = {("POST", "/api/participant/{token}/labels"): 40}
SESSION_COOKIE = "rbrl_session"
# Tables whose rows requests may change; blobs (videos, arrays) are left out of the comparison.
MUTABLE_TABLES = (
    "experiment", "run", "participant", "assignment", "query", "label", "questionnaire_response",
    "researcher_account", "server_secret", "sample_video", "checkpoint", "metric",
)


@dataclass
class Target:
    app: FastAPI
    session_factory: sessionmaker[Session]
    tokens: list[str]  # rating (open flow), its second participant, preference (open), study flow
    experiment_ids: list[int]
    run_ids: list[int]
    clip_ids: list[int]
    sample_ids: list[int]
    cookie: str  # a logged-in researcher session
    client: TestClient  # for set-up requests around the generated ones

    def _served(self, token: str) -> list[int]:
        with self.session_factory() as session:
            return list(session.scalars(
                select(Query.id).join(Participant, Participant.id == Query.participant_id)
                .where(Participant.token == token, Query.status == "served").order_by(Query.id)
            ))

    def query_ids(self, token: str | None = None) -> list[int]:
        """The queries on this participant's screen (one is served first if there is none and
        one can be), else every query."""
        if token is not None:
            served = self._served(token)
            if not served and self.client.get(f"/api/participant/{token}/next").status_code == 200:
                served = self._served(token)
            if served:
                return served
        with self.session_factory() as session:
            return list(session.scalars(select(Query.id).order_by(Query.id)))

    def query_kind(self, query_id: Any) -> str | None:
        if not isinstance(query_id, int) or isinstance(query_id, bool) or not 0 < query_id < 2**31:
            return None
        with self.session_factory() as session:
            return session.scalar(select(Query.kind).where(Query.id == query_id))

    def label_ids(self) -> list[str]:
        with self.session_factory() as session:
            return list(session.scalars(select(Label.client_id).order_by(Label.id)))


def make_flow_participant(session_factory: sessionmaker[Session], segment, clip) -> tuple[str, int, int]:
    """A study-flow participant: consent, samples, practice, condition, questionnaire, ..."""
    conditions = [RatingCondition(n_classes=2), PreferenceCondition()]
    with session_factory() as session:
        experiment = Experiment(
            name="fuzz study", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions(conditions),
            flow="study", practice_queries=1, condition_minutes=30, break_minutes=0,
        )
        session.add(experiment)
        session.flush()
        participant = create_participant(session, experiment=experiment)
        runs = assign_conditions(session, experiment=experiment, participant=participant, conditions=conditions,
                                 segment=segment, clip=clip, n_queries=4)
        session.add(SampleVideo(experiment_id=experiment.id, desired=True, caption="good", video=b"\x00\x00\x00\x18ftyp"))
        session.commit()
        return participant.token, experiment.id, runs[-1].id


@pytest.fixture
def target(settings: Settings, session_factory: sessionmaker[Session], real_segment, real_clip) -> Iterator[Target]:
    rating = make_study(
        session_factory, condition=RatingCondition(n_classes=len(CLASSES), class_labels=tuple(CLASSES)),
        segment=real_segment, clip=real_clip, n_queries=30,
    )
    preference = make_study(
        session_factory, condition=PreferenceCondition(), segment=real_segment, clip=real_clip, n_queries=15
    )
    flow_token, flow_experiment, flow_run = make_flow_participant(session_factory, real_segment, real_clip)
    set_test_password(session_factory)
    app = create_app(settings)
    with TestClient(app) as client:
        assert login(client).status_code == 303
        cookie = client.cookies.get(SESSION_COOKIE)
    assert cookie
    with session_factory() as session:
        clip_ids = list(session.scalars(select(Clip.id).order_by(Clip.id).limit(5)))
        sample_ids = list(session.scalars(select(SampleVideo.id)))
    with TestClient(app) as setup_client:
        yield Target(
            app=app, session_factory=session_factory,
            tokens=[rating.token, rating.other_token, preference.token, flow_token],
            experiment_ids=[rating.experiment_id, preference.experiment_id, flow_experiment],
            run_ids=[rating.run_id, preference.run_id, flow_run],
            clip_ids=clip_ids, sample_ids=sample_ids, cookie=cookie, client=setup_client,
        )
    try:  # schemathesis keeps each ASGI app's lifespan open for the process; end this one's
        from schemathesis.python.asgi import shutdown_lifespans

        shutdown_lifespans()
    except (ImportError, AttributeError):
        pass
    app.state.engine.dispose()


def snapshot(session_factory: sessionmaker[Session]) -> dict[str, list[tuple]]:
    """Every row of every mutable table (blob columns left out)."""
    tables = {t.name: t for t in Base.metadata.sorted_tables}
    out = {}
    with session_factory() as session:
        for name in MUTABLE_TABLES:
            table = tables[name]
            columns = [c for c in table.columns if not isinstance(c.type, LargeBinary)]
            rows = session.execute(select(*columns).order_by(*table.primary_key.columns)).all()
            out[name] = [tuple(row) for row in rows]
    return out


def changed_tables(before: dict[str, list[tuple]], after: dict[str, list[tuple]]) -> list[str]:
    return [name for name in before if before[name] != after[name]]


def _header(response: Any, name: str) -> str:
    value = response.headers.get(name) or response.headers.get(name.title()) or ""
    return value[0] if isinstance(value, list) else value


# Values at the edges of what the API's types allow, which random generation rarely hits:
# integers past 32 and 64 bits (database integer columns), NUL and path-like strings.
EDGE_INTS = [0, -1, 2**31 - 1, 2**31, 2**63 - 1, 2**63, -(2**63) - 1, 10**20]
EDGE_STRINGS = ["a\x00b", "..", "../../etc/passwd", "%00", "\u00e9\u4e2d", "x" * 300]
EDGE_TIMES = ["2024-05-01T12:00:00", "0001-01-01T00:00:00+01:00", "9999-12-31T23:59:59-01:00"]


def _pick(data: st.DataObject, name: str, real: list, edges: list) -> tuple[str, Any]:
    """Generated, real (half the time: real values get a request past its first lookup) or edge.

    The draws are the same whatever the database holds (indexes, not elements), so that
    hypothesis can replay an example.
    """
    how = data.draw(st.sampled_from(["real", "real", "generated", "edge"]), label=name)
    index = data.draw(st.integers(0, 2**16), label=f"{name} index")
    if how == "real" and real:
        return how, real[index % len(real)]
    if how == "edge":
        return how, edges[index % len(edges)]
    return "generated", None


def use_real_values(case: Any, target: Target, data: st.DataObject) -> str:
    """Replace some generated values with real ids or edge values (drawn by hypothesis, so a
    failure is reproducible); returns what was replaced."""
    replaced = []
    params = case.path_parameters if case.path_parameters is not None else {}
    choices: dict[str, tuple[list, list]] = {
        "token": (target.tokens, EDGE_STRINGS),
        "label_id": (target.label_ids(), EDGE_STRINGS),
        "experiment_id": (target.experiment_ids, EDGE_INTS),
        "run_id": (target.run_ids, EDGE_INTS),
        "clip_id": (target.clip_ids, EDGE_INTS),
        "sample_id": (target.sample_ids, EDGE_INTS),
    }
    for name, (real, edges) in choices.items():
        if name in params:
            how, value = _pick(data, name, real, edges)
            if how != "generated":
                params[name] = value
                replaced.append(f"{how} {name}")
    if not isinstance(case.body, dict):
        return ", ".join(replaced)
    body = case.body
    token = params.get("token")
    body_choices: dict[str, tuple[list, list]] = {
        # A real query id is one on this participant's screen, so that a label can be stored.
        "query_id": (target.query_ids(token if token in target.tokens else None), EDGE_INTS),
        "from_stage": (list(range(9)), EDGE_INTS),
        "client_shown_at": ([None, "2025-06-01T12:00:00Z", "2025-06-01T14:00:00+02:00"], EDGE_TIMES),
    }
    for name, (real, edges) in body_choices.items():
        if name in body or (name in ("query_id", "client_shown_at") and "id" in body):
            how, value = _pick(data, name, real, edges)
            if how != "generated":
                body[name] = value
                replaced.append(f"{how} {name}")
    if "id" in body and "query_id" in body:  # a label: often a fresh id, mostly an answer that fits
        if data.draw(st.booleans(), label="fresh label id"):  # else generated: hypothesis repeats ids (replays)
            body["id"] = data.draw(st.uuids(), label="label id").hex
            replaced.append("fresh id")
        answer = data.draw(st.sampled_from(["fits", "fits", "fits", "skip", "generated"]), label="answer")
        if answer != "generated":
            for key in ("rating", "preference", "skip"):
                body.pop(key, None)
            rating = data.draw(st.integers(0, len(CLASSES) - 1), label="rating")
            preference = data.draw(st.sampled_from([0, 1, 0.5, None]), label="preference")
            if answer == "skip":
                body["skip"] = True
            elif target.query_kind(body["query_id"]) == "preference":
                body["preference"] = preference
            else:
                body["rating"] = rating
            replaced.append(f"answer {answer}")
    return ", ".join(replaced)


def check_case(case: Any, target: Target, data: st.DataObject, *, logged_in: bool, positive: bool) -> None:
    replaced = use_real_values(case, target, data)  # may serve a query first: before the snapshot
    where = f"{case.method} {case.formatted_path} ({replaced or 'as generated'}) body={case.body!r:.300}"
    before = snapshot(target.session_factory)
    cookies = {SESSION_COOKIE: target.cookie} if logged_in else None
    try:
        response = case.call(cookies=cookies)
    except Exception as exc:  # the in-process transport re-raises what the app did not handle: a 500
        raise AssertionError(f"500 for {where}: {type(exc).__name__}: {exc}") from exc
    after = snapshot(target.session_factory)
    status = response.status_code

    assert status < 500, f"{status} for {where}: {response.text[:300]}"
    researcher = "/researcher/" in case.path or case.path.startswith(("/api/experiments", "/api/runs"))
    if researcher and not logged_in:
        assert status >= 400, f"researcher route answered {status} without a login: {where}"
        if positive:
            assert status == 401, f"{status}, not 401, without a login: {where}"
    if status >= 400:
        assert _header(response, "content-type").startswith("application/json"), f"{status} not JSON: {where}"
        body = response.json()
        assert isinstance(body, dict) and body.get("detail"), f"{status} without a detail: {where}: {body!r:.300}"
        assert changed_tables(before, after) == [], f"rejected ({status}) but changed the database: {where}"
    elif status != 204 and _header(response, "content-type").startswith("application/json"):
        case.validate_response(response, checks=[response_schema_conformance])


def fuzz_operation(operation: Any, target: Target, *, mode: GenerationMode, logged_in: bool) -> None:
    strategy = operation.as_strategy(generation_mode=mode)

    @hypothesis_settings(
        max_examples=MORE_EXAMPLES.get((operation.method.upper(), operation.path), MAX_EXAMPLES),
        deadline=None,
        derandomize=True,  # the same examples on every run: a failure here is reproducible
        database=None,
        phases=[Phase.explicit, Phase.generate],  # no shrinking: bounded time, and the report says what was sent
        suppress_health_check=list(HealthCheck),
    )
    @given(case=strategy, data=st.data())
    def run(case: Any, data: st.DataObject) -> None:
        try:
            check_case(case, target, data, logged_in=logged_in, positive=mode.is_positive)
        except AssertionError as exc:
            # The database has moved on when hypothesis replays a failing example, so the replay
            # may pass ("flaky"): keep what the first failure said.
            failures.append(str(exc))
            raise

    failures: list[str] = []
    try:
        run()
    except Exception as exc:
        if failures:
            raise AssertionError(failures[0]) from exc
        raise


def test_the_whole_json_api_survives_fuzzing(target: Target) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", target.app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 15, [f"{op.method} {op.path}" for op in operations]
    failures: list[str] = []
    for operation in operations:
        researcher = "/researcher/" in operation.path or operation.path.startswith(("/api/experiments", "/api/runs"))
        # Any string is a valid token or label id: an operation with only those has nothing to
        # make invalid (hypothesis would search in vain); the edge values above cover them.
        negatable = bool(list(operation.body)) or any(
            p.definition.get("schema", {}).get("type") != "string" for p in operation.path_parameters
        )
        modes = (GenerationMode.POSITIVE, GenerationMode.NEGATIVE) if negatable else (GenerationMode.POSITIVE,)
        for mode in modes:
            for logged_in in ((False, True) if researcher else (False,)):
                try:
                    fuzz_operation(operation, target, mode=mode, logged_in=logged_in)
                except Unsatisfiable:
                    # Nothing invalid to send (a free-form string, or no parameter at all).
                    assert mode is GenerationMode.NEGATIVE, f"{operation.method} {operation.path}: no valid request"
                except Exception as exc:  # noqa: BLE001 - collect every broken operation, then fail once
                    message = " ".join(str(exc).split()) or repr(exc)
                    failures.append(
                        f"{operation.method.upper()} {operation.path} [{mode.value}{', logged in' if logged_in else ''}]:"
                        f" {message[:700]}"
                    )
    assert not failures, "\n".join(failures)
    # The fuzzer reached past the token check: labels were stored by valid requests.
    with target.session_factory() as session:
        assert (session.scalar(select(func.count(Label.id))) or 0) > 0


# --- inputs pinned: each a clear JSON 4xx that stores nothing ---------------------------------------
# Each test tries every value and reports all that fail at once.

BIG = [2**31, 2**63, -(2**63) - 1, 10**20]


@pytest.fixture
def fuzz_client(target: Target) -> Iterator[TestClient]:
    with TestClient(target.app, raise_server_exceptions=False) as client:
        yield client


def rejection_problem(r: Any, target: Target, before: dict[str, list[tuple]], allowed=(404, 409, 422)) -> str | None:
    """Why this is not a clean rejection (a JSON 4xx with a detail that changed nothing), or None."""
    if r.status_code not in allowed:
        return f"{r.status_code} {r.text[:150]}"
    if not r.headers["content-type"].startswith("application/json") or not r.json().get("detail"):
        return f"{r.status_code} without a JSON detail: {r.text[:150]}"
    changed = changed_tables(before, snapshot(target.session_factory))
    return f"{r.status_code} but changed {changed}" if changed else None


def assert_all_rejected(target: Target, requests: list[tuple[str, Any]], allowed=(404, 409, 422)) -> None:
    problems = []
    for what, send in requests:
        before = snapshot(target.session_factory)
        problem = rejection_problem(send(), target, before, allowed)
        if problem:
            problems.append(f"{what}: {problem}")
    assert not problems, "\n".join(problems)


def served_query(client: TestClient, token: str) -> int:
    r = client.get(f"/api/participant/{token}/next")
    assert r.status_code == 200, r.text
    return int(r.json()["query_id"])


def test_out_of_range_ids_are_a_4xx(fuzz_client: TestClient, target: Target) -> None:
    """Integer ids past the database's integer columns (32-bit on PostgreSQL, 64-bit on SQLite)."""
    token = target.tokens[0]
    served_query(fuzz_client, token)
    researcher = TestClient(target.app, raise_server_exceptions=False, cookies={SESSION_COOKIE: target.cookie})
    requests: list[tuple[str, Any]] = []
    for n in BIG:
        for url in (f"/api/participant/{token}/clips/{n}-AAAAAAAAAAAAAAAAAAAAAA.mp4",
                    f"/api/participant/{token}/samples/{n}.mp4"):
            requests.append((f"GET {url}", lambda u=url: fuzz_client.get(u)))
        for url in (f"/api/researcher/experiments/{n}/participants", f"/api/experiments/{n}/dashboard",
                    f"/api/runs/{n}/dashboard"):
            requests.append((f"GET {url} (logged in)", lambda u=url: researcher.get(u)))
        body = {"id": uuid.uuid4().hex, "query_id": n, "rating": 1}
        requests.append((f"POST label with query_id {n}",
                         lambda b=body: fuzz_client.post(f"/api/participant/{token}/labels", json=b)))
    assert_all_rejected(target, requests)


def test_an_impossible_client_shown_at_is_a_422(fuzz_client: TestClient, target: Target) -> None:
    token = target.tokens[0]
    query_id = served_query(fuzz_client, token)
    requests = []
    for shown_at in (
        "2024-05-01T12:00:00",  # no time zone: the database stores aware UTC times only
        "0001-01-01T00:00:00+01:00",  # before year 1 once in UTC
        "9999-12-31T23:59:59-01:00",  # after year 9999 once in UTC
    ):
        body = {"id": uuid.uuid4().hex, "query_id": query_id, "rating": 1, "client_shown_at": shown_at}
        requests.append((f"client_shown_at {shown_at}",
                         lambda b=body: fuzz_client.post(f"/api/participant/{token}/labels", json=b)))
    assert_all_rejected(target, requests, allowed=(422,))


def test_a_nul_byte_in_a_token_or_label_id_is_a_4xx(fuzz_client: TestClient, target: Target) -> None:
    """PostgreSQL text cannot hold NUL: a lookup with one must be refused, not crash."""
    good = target.tokens[0]
    requests = [
        (f"{method} {path}", lambda m=method, p=path, b=body: fuzz_client.request(m, p, json=b))
        for method, path, body in [
            ("GET", "/api/participant/a%00b", None),
            ("GET", "/api/participant/a%00b/stage", None),
            ("GET", "/api/participant/a%00b/next", None),
            ("POST", "/api/participant/a%00b/advance", {"from_stage": 0}),
            ("POST", "/api/participant/a%00b/consent", {"from_stage": 0, "consent": True}),
            ("DELETE", f"/api/participant/{good}/labels/a%00b", None),
        ]
    ]
    assert_all_rejected(target, requests)


def test_a_replayed_label_id_with_another_answer_is_409_and_keeps_the_first(
    fuzz_client: TestClient, target: Target
) -> None:
    token = target.tokens[0]
    query_id = served_query(fuzz_client, token)
    body = {"id": uuid.uuid4().hex, "query_id": query_id, "rating": 1}
    assert fuzz_client.post(f"/api/participant/{token}/labels", json=body).status_code == 201
    assert_all_rejected(target, [
        ("another rating", lambda: fuzz_client.post(f"/api/participant/{token}/labels", json={**body, "rating": 2})),
        ("a skip", lambda: fuzz_client.post(f"/api/participant/{token}/labels",
                                            json={"id": body["id"], "query_id": query_id, "skip": True})),
    ], allowed=(409,))
    with target.session_factory() as session:
        participant = session.scalars(select(Participant).where(Participant.token == token)).one()
        stored = session.scalars(select(Label).where(Label.participant_id == participant.id))
        assert [(label.client_id, label.rating) for label in stored] == [(body["id"], 1)]
