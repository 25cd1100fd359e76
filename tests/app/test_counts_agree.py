"""Every place a researcher reads a participant's numbers agrees, for any history (hypothesis).

Generated histories of participants (ratings, preferences, skips, undos, practice labels,
reloads, waiting past a condition's end, a server restart; the study flow and the open flow;
one or two conditions) are played against the real participant API. A model of the history
predicts what the API accepts, and then the dashboard JSON, the experiment page,
`sessions.csv`, `labels.csv`, `python -m app participants list --json` and `python -m app status
--json` must all show the model's labels given, skips, practice and undone labels, labels per
minute and each condition's state.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import random
import re
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app import cli
from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.experiments.balancing import add_participants
from app.main import create_app
from app.models import Assignment, Experiment, Label, Participant, Query, Run
from app.participants import flow
from app.settings import Settings
from tests.app.participants.test_flow import open_link
from tests.conftest import add_preference_queries, add_rating_queries

pytestmark = pytest.mark.slow

CONDITION_MINUTES = 3.0
BREAK_MINUTES = 1.0
QUERIES_PER_RUN = 40  # more than a history can answer
CONDITIONS = {
    "rating-2": RatingCondition(n_classes=2),
    "rating-4": RatingCondition(n_classes=4),
    "preference": PreferenceCondition(),
}

# --- generated histories ---------------------------------------------------------------------

Action = tuple  # ("open", p) | ("label", p, skip) | ("undo", p) | ("advance", p) | ("wait", minutes) | ("restart",)


@dataclass(frozen=True)
class Setup:
    flow: str
    conditions: tuple[str, ...]
    practice_queries: int
    break_minutes: float
    n_participants: int


setups = st.one_of(
    st.builds(
        Setup,
        flow=st.just("study"),
        conditions=st.lists(st.sampled_from(sorted(CONDITIONS)), min_size=1, max_size=2, unique=True).map(tuple),
        practice_queries=st.sampled_from([0, 2]),
        break_minutes=st.sampled_from([0.0, BREAK_MINUTES]),
        n_participants=st.integers(1, 2),
    ),
    st.builds(
        Setup,
        flow=st.just("open"),
        conditions=st.sampled_from(sorted(CONDITIONS)).map(lambda c: (c,)),
        practice_queries=st.just(0),
        break_minutes=st.just(0.0),
        n_participants=st.integers(1, 2),
    ),
)


def actions(n_participants: int) -> st.SearchStrategy[list[Action]]:
    p = st.integers(0, n_participants - 1)
    one = st.one_of(
        st.tuples(st.just("open"), p),
        st.tuples(st.just("label"), p, st.booleans()),  # an answer or a skip
        st.tuples(st.just("label"), p, st.just(False)),  # answers are the most common
        st.tuples(st.just("undo"), p),
        st.tuples(st.just("advance"), p),
        st.tuples(st.just("wait"), st.sampled_from([0.5, 1.0, 2.0, 3.5])),
        st.tuples(st.just("restart")),
    )
    return st.lists(one, min_size=1, max_size=30)


histories = setups.flatmap(lambda s: st.tuples(st.just(s), actions(s.n_participants)))

# --- the model -------------------------------------------------------------------------------


@dataclass
class ConditionModel:
    name: str
    started: bool = False
    finished: bool = False
    elapsed: float = 0.0  # minutes since it started
    given: int = 0
    skipped: int = 0
    practice: int = 0  # practice labels and skips that stand
    undone: int = 0  # every label taken back, practice or not
    stacks: dict[bool, list[bool]] = field(default_factory=lambda: {False: [], True: []})  # practice -> skip flags

    def state(self, timed: bool) -> str:
        if not self.started:
            return "not started"
        if self.finished:
            return "finished"
        if timed and self.elapsed >= CONDITION_MINUTES:
            return "time up"
        return "labelling"


@dataclass
class ParticipantModel:
    token: str
    code: str
    stages: list[flow.Stage]
    conditions: list[ConditionModel]
    practice_queries: int
    opened: bool = False
    stage: int = 0
    in_stage: float = 0.0  # minutes in the current stage

    @property
    def kind(self) -> str:
        return self.stages[self.stage].kind

    @property
    def current(self) -> ConditionModel | None:
        position = self.stages[self.stage].position
        return self.conditions[position] if position is not None else None


# --- playing a history -----------------------------------------------------------------------


def make_experiment(session_factory: sessionmaker[Session], setup: Setup, real_segment, real_clip) -> tuple[int, list[ParticipantModel]]:  # type: ignore[no-untyped-def]
    conditions = [CONDITIONS[c] for c in setup.conditions]
    with session_factory() as session:
        experiment = Experiment(
            name="agree", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions(conditions),
            flow=setup.flow, practice_queries=setup.practice_queries, condition_minutes=CONDITION_MINUTES,
            break_minutes=setup.break_minutes, questionnaire_after_condition=None, questionnaire_final=None,
            total_steps=10_000,
        )
        session.add(experiment)
        session.flush()
        added = add_participants(session, experiment=experiment, n=setup.n_participants, rng=random.Random(0))
        models = []
        for participant in added:
            runs = [a.run for a in participant.assignments]
            for run in runs:
                add = add_rating_queries if run.feedback_kind == "rating" else add_preference_queries
                add(session, run_id=run.id, segment=real_segment, clip=real_clip, n=QUERIES_PER_RUN)
            names = [c.name for c in conditions]
            order = [names[[_key(c) for c in conditions].index(_run_key(r))] for r in runs]
            models.append(
                ParticipantModel(
                    participant.token, participant.code, flow.stages_for(experiment, len(runs)),
                    [ConditionModel(name) for name in order], setup.practice_queries,
                )
            )
        session.commit()
        return experiment.id, models


def _key(c: RatingCondition | PreferenceCondition) -> tuple:
    return (c.kind, getattr(c, "n_classes", None))


def _run_key(run: Run) -> tuple:
    return (run.feedback_kind, run.n_classes)


_TIMES = {
    Participant: ("stage_started_at",),
    Assignment: ("started_at", "ends_at", "finished_at"),
    Label: ("answered_at", "shown_at", "client_shown_at", "undone_at"),
    Query: ("shown_at",),
}


def wait(session_factory: sessionmaker[Session], experiment_id: int, minutes: float) -> None:
    """As if `minutes` passed: every stored time of the experiment's participants moves back
    (in Python: SQLite stores times as text, so no date arithmetic in SQL)."""
    delta = timedelta(minutes=minutes)
    with session_factory() as session:
        people = select(Participant.id).where(Participant.experiment_id == experiment_id)
        owner = {Participant: Participant.id, Assignment: Assignment.participant_id, Label: Label.participant_id,
                 Query: Query.participant_id}  # fmt: skip
        for model, columns in _TIMES.items():
            for row in session.scalars(select(model).where(owner[model].in_(people))):
                for name in columns:
                    if getattr(row, name) is not None:
                        setattr(row, name, getattr(row, name) - delta)
        session.commit()


def play(client: TestClient, action: Action, people: list[ParticipantModel], timed: bool) -> None:
    """Do one action through the API, and check the API accepts exactly what the model says."""
    kind = action[0]
    if kind in ("wait", "restart"):
        return
    person = people[action[1]]
    if kind == "open":
        open_link(client, person.token)
        if not person.opened and person.kind == "condition":
            assert person.current is not None
            person.current.started = True
        person.opened = True
        return
    if not person.opened:
        return  # nobody acts on a link they have not opened
    token = person.token
    condition = person.current
    stage_kind = person.kind
    if kind == "label":
        skip = action[2]
        practice = stage_kind == "practice"
        assert condition is not None or stage_kind not in ("practice", "condition")
        open_ = (
            practice and condition is not None and condition.practice < person.practice_queries
        ) or (stage_kind == "condition" and condition is not None and condition.state(timed) == "labelling")
        query = client.get(f"/api/participant/{token}/next")
        if not open_:
            assert query.status_code == 409, (stage_kind, query.text)
            return
        assert query.status_code == 200, query.text
        body: dict = {"id": uuid.uuid4().hex, "query_id": query.json()["query_id"]}
        if skip:
            body["skip"] = True
        elif query.json()["kind"] == "rating":
            body["rating"] = len(query.json()["classes"]) - 1
        else:
            body["preference"] = 1
        answer = client.post(f"/api/participant/{token}/labels", json=body)
        assert answer.status_code == 201, answer.text
        assert condition is not None
        condition.stacks[practice].append(skip)
        if practice:
            condition.practice += 1
        elif skip:
            condition.skipped += 1
        else:
            condition.given += 1
        assert answer.json()["labels_given"] == (
            len([s for s in condition.stacks[True] if not s]) if practice else condition.given
        )
    elif kind == "undo":
        practice = stage_kind == "practice"
        response = client.delete(f"/api/participant/{token}/labels/last")
        open_ = practice or (stage_kind == "condition" and condition is not None and condition.state(timed) == "labelling")
        if not open_:
            assert response.status_code == 409, (stage_kind, response.text)
            return
        assert condition is not None
        if not condition.stacks[practice]:
            assert response.status_code == 404, response.text
            return
        assert response.status_code == 200, response.text
        skip = condition.stacks[practice].pop()
        condition.undone += 1
        if practice:
            condition.practice -= 1
        elif skip:
            condition.skipped -= 1
        else:
            condition.given -= 1
    elif kind == "advance":
        if stage_kind == "consent":
            response = client.post(f"/api/participant/{token}/consent", json={"from_stage": person.stage, "consent": True})
            allowed = True
        else:
            response = client.post(f"/api/participant/{token}/advance", json={"from_stage": person.stage})
            allowed = (
                stage_kind in ("samples", "practice")
                or (stage_kind == "condition" and condition is not None and condition.state(timed) == "time up")
                or (stage_kind == "break" and person.in_stage >= BREAK_MINUTES)
            )
        if not allowed:
            assert response.status_code == 409, (stage_kind, response.text)
            return
        assert response.status_code == 200, (stage_kind, response.text)
        if stage_kind == "condition" and condition is not None:
            condition.finished = True
        person.stage += 1
        person.in_stage = 0.0
        if person.kind == "condition" and person.current is not None:
            person.current.started = True


def pass_time(people: list[ParticipantModel], minutes: float) -> None:
    for person in people:
        if not person.opened:
            continue
        person.in_stage += minutes
        for condition in person.conditions:
            if condition.started and not condition.finished:
                condition.elapsed += minutes


# --- reading every surface -------------------------------------------------------------------


def run_cli(argv: list[str]) -> object:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(argv) == 0
    return json.loads(out.getvalue())


def csv_rows(researcher: TestClient, experiment_id: int, table: str) -> list[dict[str, str]]:
    response = researcher.get(f"/experiments/{experiment_id}/export/{table}.csv")
    assert response.status_code == 200, response.text
    return list(csv.DictReader(io.StringIO(response.text)))


def page_labels(html: str, code: str) -> dict[str, str]:
    """The experiment page's labels per condition in this participant's row."""
    row = re.search(rf'<code class="code">{code}</code>(.*?)</tr>', html, re.S)
    assert row, f"no row for {code}"
    return dict(re.findall(r'data-condition="([^"]+)">([^<]*)<', row.group(1)))


def check_surfaces(
    researcher: TestClient, experiment_id: int, people: list[ParticipantModel], timed: bool, names: tuple[str, ...]
) -> None:
    board = researcher.get(f"/api/experiments/{experiment_id}/dashboard").json()
    page = researcher.get(f"/experiments/{experiment_id}").text
    sessions = {r["participant_code"]: r for r in csv_rows(researcher, experiment_id, "sessions")}
    labels = csv_rows(researcher, experiment_id, "labels")
    listed = {r["code"]: r for r in run_cli(["participants", "list", str(experiment_id), "--json"])}  # type: ignore[union-attr]
    (status,) = run_cli(["status", str(experiment_id), "--json"])  # type: ignore[misc]

    for person in people:
        mine = sorted((a for a in board["assignments"] if a["participant_code"] == person.code), key=lambda a: a["position"])
        on_page = page_labels(page, person.code)
        for position, model in enumerate(person.conditions):
            state = model.state(timed)
            where = f"{person.code} condition {position + 1} ({model.name})"
            # The dashboard.
            a = mine[position]
            assert (a["condition"], a["state"], a["labels"], a["skipped"]) == (
                model.name, state, model.given, model.skipped
            ), where
            # sessions.csv.
            s = sessions[person.code]
            p = f"condition_{position + 1}_"
            assert (s[p + "condition"], s[p + "labels"], s[p + "skipped"]) == (
                model.name, str(model.given), str(model.skipped)
            ), where
            assert (s[p + "started_at"] != "", s[p + "finished_at"] != "") == (model.started, model.finished), where
            assert (s[p + "ended_early"], a["ended_early"]) == ("", None), where  # no run ends in these histories
            # Labels per minute: over the whole condition once its time is up (a study condition
            # ends when its time is up, however late the participant moves on), live before.
            if state in ("time up", "finished"):
                expected = model.given / CONDITION_MINUTES
                assert a["labels_per_minute"] == pytest.approx(expected), where
                assert float(s[p + "labels_per_minute"]) == pytest.approx(expected), where
                # Over the minutes a clip was on offer: the whole condition (its clips never ran out).
                assert float(s[p + "active_minutes"]) == pytest.approx(CONDITION_MINUTES), where
                assert a["active_minutes"] == pytest.approx(CONDITION_MINUTES), where
            else:
                assert s[p + "labels_per_minute"] == "", where
                if state == "labelling" and model.elapsed >= 0.5:
                    assert a["labels_per_minute"] == pytest.approx(model.given / model.elapsed, rel=0.1), where
            # labels.csv: every label with its flags.
            rows = [r for r in labels if r["participant_code"] == person.code and r["condition"] == model.name]
            live = [r for r in rows if r["undone_at"] == ""]
            real = [r for r in live if r["practice"] == "false"]
            assert (
                sum(r["skipped"] == "false" for r in real), sum(r["skipped"] == "true" for r in real),
                sum(r["practice"] == "true" for r in live), len(rows) - len(live),
            ) == (model.given, model.skipped, model.practice, model.undone), where
            # The experiment page and `participants list`.
            assert on_page[model.name] == str(model.given), where
            c = listed[person.code]["conditions"][position]
            assert (c["name"], c["state"], c["labels"], c["skipped"]) == (model.name, state, model.given, model.skipped)
            assert listed[person.code]["labels"][model.name] == model.given, where
    # `status` and the dashboard's per-condition totals.
    for name in names:
        total = sum(c.given for person in people for c in person.conditions if c.name == name)
        assert status["labels_by_condition"][name] == total, name
        assert sum(r["labels"] for r in board["runs"] if r["condition"] == name) == total, name
    assert status["labels"] == sum(c.given for person in people for c in person.conditions)


# --- the test --------------------------------------------------------------------------------


@contextlib.contextmanager
def participant_app(settings_: Settings) -> Iterator[TestClient]:
    app = create_app(settings_)
    with TestClient(app) as client:
        yield client
    app.state.engine.dispose()


@hypothesis_settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
)
@given(history=histories)
def test_every_surface_shows_the_same_numbers(
    history: tuple[Setup, list[Action]],
    researcher_client: TestClient,
    session_factory: sessionmaker[Session],
    settings: Settings,
    monkeypatch: pytest.MonkeyPatch,
    real_segment,
    real_clip,
) -> None:
    setup, steps = history
    monkeypatch.setenv("DATABASE_URL", settings.database_url)  # the CLI reads its settings from the environment
    experiment_id, people = make_experiment(session_factory, setup, real_segment, real_clip)
    timed = setup.flow == "study"
    stack = contextlib.ExitStack()
    client = stack.enter_context(participant_app(settings))
    try:
        for action in steps:
            if action[0] == "restart":  # the server restarts: a new process on the same database
                stack.close()
                stack = contextlib.ExitStack()
                client = stack.enter_context(participant_app(settings))
            elif action[0] == "wait":
                wait(session_factory, experiment_id, action[1])
                pass_time(people, action[1])
            else:
                play(client, action, people, timed)
        check_surfaces(researcher_client, experiment_id, people, timed, setup.conditions)
    finally:
        stack.close()
