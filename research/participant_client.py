"""A participant, as a program: the one client of the participant API.

Two ways in, one interface (`next`, `label`), so a scripted rater behaves the same whichever
it uses:

- `ParticipantClient` speaks HTTP to a running web app, as a browser would: the scripted
  rater, the benchmarks and the integration tests use it. A busy server (502, 503, 504) or a
  lost connection repeats the identical request (the label's client id makes a repeated POST
  idempotent); any other refusal raises `ParticipantApiError` with the API's machine `code`
  (docs/api.md, "Error codes"). Besides labelling it walks the study flow (`start`, `stage`,
  `consent`, `advance`, `questionnaire`), undoes, and fetches clips and sample videos.
- `InProcessParticipant` calls the web app's own service functions (app.participants.labelling)
  on a database session: the same rules and the same rows as over HTTP, without a server.
  The learning benchmark uses it to answer the worker's queries.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import httpx
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger(__name__)
T = TypeVar("T")

RETRY_BACKOFF_S = (0.2, 0.5, 1.0, 2.0, 4.0)
"""Waits before each repeat of a request that met a busy server or a connection error."""

RETRY_STATUSES = frozenset({502, 503, 504})
"""Statuses that mean "try again": the database busy (503 database_unavailable) or a proxy in
front that cannot reach the app. A 500 is a bug, which a repeat does not fix."""


class ParticipantApiError(Exception):
    """A refusal of the participant API: its status and its machine `code` (docs/api.md's table)."""

    def __init__(self, response: httpx.Response) -> None:
        self.response = response
        self.status = response.status_code
        try:
            body = response.json()
        except ValueError:
            body = None
        body = body if isinstance(body, dict) else {}
        self.code: str = str(body.get("code") or "")
        self.detail: Any = body.get("detail", response.text[:300])
        self.fields: dict[str, dict[str, str]] = dict(body.get("fields") or {})
        try:
            where = f"{response.request.method} {response.request.url}: "
        except RuntimeError:  # a response made by hand, without its request
            where = ""
        super().__init__(f"{where}{self.status} {self.code or '(no code)'}: {self.detail}")


def _checked(response: httpx.Response) -> httpx.Response:
    if response.is_error:
        raise ParticipantApiError(response)
    return response

Answer = int | float | None
"""A rating class, a preference (0 = first clip, 1 = second, 0.5 = equal), or None for a skip."""


@dataclass(frozen=True)
class Waiting:
    """Why nothing was ready (the next endpoint's Wait-* headers, app.participants.admission)."""

    workers_alive: int | None
    place: int | None  # the run's place in line for a worker; None: a worker trains it now (or it is paused)
    estimated_wait_s: float | None  # None: cannot be told
    paused: bool = False  # a researcher paused the run (Wait-Paused): it waits until they resume it

    @classmethod
    def from_response(cls, response: httpx.Response) -> Waiting:
        def number(name: str) -> float | None:
            value = response.headers.get(name)
            return float(value) if value is not None else None

        workers, place = number("Wait-Workers"), number("Wait-Place")
        return cls(
            None if workers is None else int(workers), None if place is None else int(place), number("Wait-Estimate-S"),
            paused=response.headers.get("Wait-Paused") == "1",
        )


@dataclass(frozen=True)
class ServedQuery:
    """A query on the participant's screen."""

    query_id: int
    kind: str
    clip_urls: tuple[str, ...]
    classes: tuple[str, ...]
    clip_ids: tuple[int, ...] = ()
    upcoming_query_id: int | None = None
    """The query the page preloads to show next, if the server has one ready."""
    practice: bool = False
    labels_given: int | None = None


@dataclass(frozen=True)
class LabelResult:
    stored: bool
    """False when the server refused it with a 409 (`code` says why: the query answered or
    taken meanwhile, the condition's time up, the id reused with another answer)."""
    labels_given: int | None = None
    client_id: str | None = None
    created: bool = False
    """True for a new label (201); False for a replay of an id already stored (200)."""
    code: str | None = None


@dataclass(frozen=True)
class StoredLabel:
    """A label as the API shows it (the answer to an undo)."""

    client_id: str
    query_id: int
    undone: bool
    labels_given: int


@dataclass(frozen=True)
class Stage:
    """Where the participant is in the study (GET …/stage and every flow POST)."""

    index: int
    total: int
    kind: str
    position: int | None
    questionnaire: str | None
    seconds_left: float | None
    practice_left: int | None
    condition_kind: str | None
    classes: tuple[str, ...]
    labels_given: int
    started_at: str | None = None
    ends_at: str | None = None
    """The stage's stored start and end (ISO 8601, the server's clock)."""

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> Stage:
        condition = body.get("condition") or {}
        return cls(
            index=int(body["index"]), total=int(body["total"]), kind=str(body["kind"]),
            position=body.get("position"), questionnaire=body.get("questionnaire"),
            seconds_left=body.get("seconds_left"), practice_left=body.get("practice_left"),
            condition_kind=condition.get("kind"), classes=tuple(condition.get("classes") or ()),
            labels_given=int(body.get("labels_given") or 0),
            started_at=body.get("started_at"), ends_at=body.get("ends_at"),
        )


@dataclass(frozen=True)
class ParticipantStatus:
    """GET /api/participant/{token}: the open condition, if any."""

    labels_given: int
    classes: tuple[str, ...]
    kind: str | None
    ends_at: str | None


@dataclass(frozen=True)
class Media:
    """A clip or sample video as served: the bytes, and the range they are of."""

    content: bytes
    content_type: str
    partial: bool
    """A 206 answer to a range request."""
    content_range: str | None


@dataclass
class RequestStats:
    retries: int = 0
    """Requests repeated after a busy server or a connection error."""
    transport_errors: int = 0
    """Of those, the ones that met no answer at all (a refused or broken connection)."""
    empty_polls: int = 0
    """Asks for a query when none was ready."""


def split_participant_url(participant_url: str) -> tuple[str, str]:
    """'http://host:port[/prefix]/p/<token>' -> ('http://host:port[/prefix]', token).

    A relative '/p/<token>' gives base '' (for a client with its own base_url).
    """
    head, sep, token = participant_url.rstrip("/").rpartition("/p/")
    if not sep or not token or "/" in token:
        raise ValueError(f"not a participant link (…/p/<token>): {participant_url!r}")
    return head, token


def new_client_id() -> str:
    return uuid.uuid4().hex


def _label_body(
    query_id: int, answer: Answer, kind: str, client_id: str, response_ms: float | None = None
) -> dict[str, Any]:
    body: dict[str, Any] = {"id": client_id, "query_id": query_id}
    if answer is None:
        body["skip"] = True
    elif kind == "rating":
        body["rating"] = int(answer)
    else:
        body["preference"] = answer
    if response_ms is not None:
        body["response_ms"] = round(response_ms, 1)
    return body


class ParticipantClient:
    """The participant API over HTTP, for one participant link.

    `backoff_s` are the waits before each repeat of a request that met a busy server or a lost
    connection (`()`: no repeats, the answer or the error as it came); with `retry_until` (a
    `time.monotonic()` time) it goes on repeating at the last wait until then (a server that is
    being restarted). `stop` (an Event) ends such waiting: the request then raises
    `RequestStopped`.
    """

    def __init__(
        self, participant_url: str, *, http: httpx.Client | None = None, timeout_s: float = 30.0,
        backoff_s: Sequence[float] = RETRY_BACKOFF_S, retry_until: float | None = None,
        stop: Any | None = None,
    ) -> None:
        self.base, self.token = split_participant_url(participant_url)
        self.api = f"{self.base}/api/participant/{self.token}"
        self._own_http = http is None
        self.http = http if http is not None else httpx.Client(timeout=timeout_s)
        self.backoff_s = tuple(backoff_s)
        self.retry_until = retry_until
        self.stop = stop
        self.stats = RequestStats()
        self.retry_after_s = 2.0
        """The server's last Retry-After when nothing was ready."""
        self.waiting: Waiting | None = None
        """Why nothing was ready at the last `next` (None once a query came)."""

    def _wait_before(self, attempt: int) -> float | None:
        """The wait before repeat number `attempt` (0-based), or None: give up."""
        if attempt < len(self.backoff_s):
            return self.backoff_s[attempt]
        if self.retry_until is not None and self.backoff_s and time.monotonic() < self.retry_until:
            return self.backoff_s[-1]
        return None

    def request(
        self, method: str, url: str, *, json: dict[str, Any] | None = None, headers: dict[str, str] | None = None
    ) -> httpx.Response:
        """Send, repeating the identical request on a busy server or a connection error; the
        answer is returned whatever its status."""
        attempt = 0
        while True:
            if self.stop is not None and self.stop.is_set():
                raise RequestStopped(f"{method} {url}: stopped")
            try:
                response = self.http.request(method, url, json=json, headers=headers)
            except httpx.TransportError as exc:
                wait = self._wait_before(attempt)
                if wait is None:
                    raise
                log.warning("%s %s failed (%s); retrying", method, url, exc)
                self.stats.transport_errors += 1
            else:
                if response.status_code not in RETRY_STATUSES:
                    return response
                wait = self._wait_before(attempt)
                if wait is None:
                    return response
                log.warning("%s %s: %d; retrying", method, url, response.status_code)
                wait = retry_after(response, wait) if attempt < len(self.backoff_s) else wait
            self.stats.retries += 1
            attempt += 1
            time.sleep(wait)

    # --- the study flow (the study page's requests; each answers the stage now) ---------------

    def start(self) -> Stage:
        """Begin the study, as the page does when the participant opens it (idempotent)."""
        return Stage.from_json(_checked(self.request("POST", f"{self.api}/start")).json())

    def stage(self) -> Stage:
        return Stage.from_json(_checked(self.request("GET", f"{self.api}/stage")).json())

    def consent(self, from_stage: int, *, consent: bool = True) -> Stage:
        body = {"from_stage": from_stage, "consent": consent}
        return Stage.from_json(_checked(self.request("POST", f"{self.api}/consent", json=body)).json())

    def advance(self, from_stage: int) -> Stage:
        """Leave stage `from_stage` (safe to repeat); ParticipantApiError with e.g. code
        `condition_running` or `break_not_over` while the server does not allow it yet."""
        body = {"from_stage": from_stage}
        return Stage.from_json(_checked(self.request("POST", f"{self.api}/advance", json=body)).json())

    def questionnaire(self, from_stage: int, answers: dict[str, int | str | None]) -> Stage:
        body = {"from_stage": from_stage, "answers": answers}
        return Stage.from_json(_checked(self.request("POST", f"{self.api}/questionnaire", json=body)).json())

    def status(self) -> ParticipantStatus:
        body = _checked(self.request("GET", self.api)).json()
        return ParticipantStatus(
            labels_given=int(body["labels_given"]), classes=tuple(body.get("classes") or ()),
            kind=body.get("kind"), ends_at=body.get("ends_at"),
        )

    # --- labelling ----------------------------------------------------------------------------

    def next(self) -> ServedQuery | None:
        """The query on screen now; None (and `retry_after_s` set) when nothing is ready."""
        response = _checked(self.request("GET", f"{self.api}/next"))
        if response.status_code == 204:
            self.stats.empty_polls += 1
            self.retry_after_s = retry_after(response, 2.0)
            self.waiting = Waiting.from_response(response)
            return None
        self.waiting = None
        body = response.json()
        upcoming = body.get("upcoming")
        return ServedQuery(
            query_id=int(body["query_id"]),
            kind=str(body["kind"]),
            clip_urls=tuple(str(c["url"]) for c in body["clips"]),
            classes=tuple(body.get("classes") or ()),
            clip_ids=tuple(int(c["id"]) for c in body["clips"]),
            upcoming_query_id=int(upcoming["query_id"]) if upcoming else None,
            practice=bool(body.get("practice")),
            labels_given=body.get("labels_given"),
        )

    def label(
        self, query: ServedQuery, answer: Answer, *, client_id: str | None = None, response_ms: float | None = None
    ) -> LabelResult:
        """POST the answer (None: a skip) under `client_id` (default: a fresh one). A 409 is
        returned as not stored, with its code; any other refusal raises ParticipantApiError."""
        client_id = client_id or new_client_id()
        body = _label_body(query.query_id, answer, query.kind, client_id, response_ms)
        response = self.request("POST", f"{self.api}/labels", json=body)
        if response.status_code == 409:
            error = ParticipantApiError(response)
            log.warning("query %s: %s", query.query_id, error)
            return LabelResult(stored=False, client_id=client_id, code=error.code)
        stored = _checked(response).json()
        return LabelResult(
            stored=True, labels_given=stored.get("labels_given"), client_id=client_id,
            created=response.status_code == 201,
        )

    def undo(self, client_id: str = "last") -> StoredLabel:
        """Undo the label with this client id (it must be the last; safe to repeat), or the last."""
        body = _checked(self.request("DELETE", f"{self.api}/labels/{client_id}")).json()
        return StoredLabel(
            client_id=str(body["id"]), query_id=int(body["query_id"]), undone=bool(body["undone"]),
            labels_given=int(body["labels_given"]),
        )

    # --- media --------------------------------------------------------------------------------

    def media(self, url: str, *, first_byte: int | None = None, last_byte: int | None = None) -> Media:
        """A clip (a served query's url) or a sample video, whole or a byte range of it, as a
        `<video>` element asks for it."""
        headers = None
        if first_byte is not None or last_byte is not None:
            headers = {"Range": f"bytes={first_byte or 0}-{'' if last_byte is None else last_byte}"}
        response = _checked(self.request("GET", self.base + url if url.startswith("/") else url, headers=headers))
        return Media(
            content=response.content, content_type=response.headers.get("content-type", ""),
            partial=response.status_code == 206, content_range=response.headers.get("content-range"),
        )

    def sample_url(self, sample_id: int) -> str:
        return f"{self.api}/samples/{sample_id}.mp4"

    def close(self) -> None:
        if self._own_http:
            self.http.close()

    def __enter__(self) -> ParticipantClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class RequestStopped(Exception):
    """A request given up because the client's `stop` event was set while it waited to repeat."""


def retry_after(response: httpx.Response, default: float) -> float:
    try:
        return max(0.0, float(response.headers["retry-after"]))
    except (KeyError, ValueError):
        return default


class InProcessParticipant:
    """The same participant through the web app's service functions, on `session_factory`.

    A database that is busy (SQLite locked, PostgreSQL lock time-out) is waited out and the
    call repeated, as the web app's 503 + Retry-After has an HTTP client do.
    """

    def __init__(self, session_factory: sessionmaker[Session], token: str) -> None:
        self.session_factory = session_factory
        self.token = token
        self.stats = RequestStats()
        self.retry_after_s = 0.05

    def _retrying(self, call: Callable[[], T]) -> T:
        from sqlalchemy.exc import OperationalError

        for attempt in range(len(RETRY_BACKOFF_S) + 1):
            try:
                return call()
            except OperationalError as exc:
                if attempt == len(RETRY_BACKOFF_S):
                    raise
                log.warning("database busy (%s); retrying", exc.orig)
                self.stats.retries += 1
                time.sleep(RETRY_BACKOFF_S[attempt])
        raise AssertionError("unreachable")

    def next(self) -> ServedQuery | None:
        return self._retrying(self._next)

    def label(
        self, query: ServedQuery, answer: Answer, *, client_id: str | None = None, response_ms: float | None = None
    ) -> LabelResult:
        # One client id for every try: a repeated call after a lost commit is stored once.
        client_id = client_id or new_client_id()
        return self._retrying(lambda: self._label(query, answer, client_id, response_ms))

    def _next(self) -> ServedQuery | None:
        from app.models import utcnow
        from app.participants import labelling

        with self.session_factory() as session:
            participant = labelling.get_participant(session, token=self.token)
            result = labelling.next_queries(session, participant=participant, now=utcnow(), ahead=0)
            if not result.queries:
                self.stats.empty_polls += 1
                return None
            query = result.queries[0]
            clips = [query.clip_a_id] + ([query.clip_b_id] if query.clip_b_id is not None else [])
            return ServedQuery(
                query_id=query.id,
                kind=query.kind,
                clip_urls=tuple(f"clip:{clip_id}" for clip_id in clips),
                classes=tuple(result.target.run.class_labels or ()),
                clip_ids=tuple(clips),
                practice=bool(result.target.practice),
                labels_given=result.labels_given,
            )

    def _label(self, query: ServedQuery, answer: Answer, client_id: str, response_ms: float | None) -> LabelResult:
        from app.errors import Conflict
        from app.models import utcnow
        from app.participants import labelling
        from app.schemas import LabelIn

        data = LabelIn(**_label_body(query.query_id, answer, query.kind, client_id, response_ms))
        with self.session_factory() as session:
            participant = labelling.get_participant(session, token=self.token)
            try:
                result = labelling.submit_label(session, participant=participant, data=data, now=utcnow())
            except Conflict as exc:
                session.rollback()
                log.warning("query %s: %s", query.query_id, exc)
                return LabelResult(stored=False, client_id=client_id, code=exc.code.value)
            session.commit()
            return LabelResult(
                stored=True, labels_given=result.labels_given, client_id=client_id, created=result.created
            )
