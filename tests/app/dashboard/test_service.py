"""The researcher's dashboard: its numbers on a study built with fixed times, and its routes."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient
from sqlalchemy import event
from sqlalchemy.orm import Session, sessionmaker

from app.clips.service import researcher_clip_url
from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.dashboard import service as dashboard
from app.dashboard import routes as dashboard_routes
from app.export import routes as export_routes
from app.models import (
    Assignment,
    Clip,
    Experiment,
    Label,
    Metric,
    Participant,
    Query,
    Run,
    Segment,
)
from app.participants import labelling
from app.vocabulary import REWARD_METRICS, MetricName

T0 = datetime(2024, 5, 1, 10, 0, tzinfo=timezone.utc)
NOW = T0 + timedelta(minutes=25)
CLASSES = ["mauvais", "bien", "très bien"]


def minutes(n: float) -> datetime:
    return T0 + timedelta(minutes=n)


def add_clip(session: Session, run: Run, *, env_step: int = 100, true_return: float | None = 1.0) -> Clip:
    segment = Segment(
        run_id=run.id, env_step=env_step, n_steps=30, observations=b"", actions=b"", qpos=b"", qvel=b"",
        true_return=true_return, created_at=T0,
    )  # fmt: skip
    session.add(segment)
    session.flush()
    clip = Clip(
        segment_id=segment.id, video=b"not really a video", fps=20, n_frames=30, width=8, height=8, created_at=T0
    )
    session.add(clip)
    session.flush()
    return clip


def add_query(session: Session, run: Run, *, status: str = "answered", participant: Participant | None = None) -> Query:
    kind = run.feedback_kind
    query = Query(
        run_id=run.id, kind=kind, status=status, clip_a_id=add_clip(session, run).id,
        clip_b_id=add_clip(session, run).id if kind == "preference" else None,
        participant_id=participant.id if participant else None, created_at=T0,
    )  # fmt: skip
    session.add(query)
    session.flush()
    return query


_client_ids = iter(range(1, 1_000_000))


def add_label(
    session: Session,
    run: Run,
    participant: Participant,
    *,
    at: datetime,
    response_ms: float | None = 1000.0,
    **values: object,
) -> Label:
    query = add_query(session, run, participant=participant)
    label = Label(
        client_id=f"c{next(_client_ids)}", query_id=query.id, participant_id=participant.id, run_id=run.id,
        shown_at=at - timedelta(milliseconds=response_ms or 0), answered_at=at, response_ms=response_ms, **values,
    )  # fmt: skip
    session.add(label)
    session.flush()
    return label


@dataclass(frozen=True)
class Board:
    experiment_id: int
    rating_run: int
    preference_run: int
    p1: int
    p2: int
    p3: int
    latest_clip: int
    assignments: dict[str, int]


def build_study(session: Session, *, ground_truth: bool = True) -> Board:
    """Two conditions (rating-3, preference), three participants, labels at fixed times.

    At NOW (T0 + 25 min):
      P1 rating: started T0, ends T0+30 → 25 active min; 3 labels (+1 undone, +1 practice, +1 skip)
      P2 rating: started T0, finished T0+10 → 10 min; 2 labels.  P2 preference: started T0+20 → 5 min; 5 labels
      P3 rating: started T0, ends T0+20, not finished → time up, 20 min; no labels.  P1 preference: not started.
    """
    experiment = Experiment(
        name="dashboard test", env_id="HalfCheetah-v5", env_kwargs={}, total_steps=10_000,
        conditions=dump_conditions([RatingCondition(n_classes=3, class_labels=tuple(CLASSES)), PreferenceCondition()]),
        ground_truth_meaningful=ground_truth, created_at=T0,
    )  # fmt: skip
    session.add(experiment)
    session.flush()
    rating = Run(
        experiment_id=experiment.id, feedback_kind="rating", class_labels=CLASSES, status="done",
        env_steps=10_000, total_steps=10_000, created_at=T0, started_at=T0, finished_at=minutes(60),
    )  # fmt: skip
    preference = Run(
        experiment_id=experiment.id, feedback_kind="preference", class_labels=[], status="running",
        env_steps=2_500, total_steps=10_000, created_at=T0, started_at=T0,
    )  # fmt: skip
    session.add_all([rating, preference])
    session.flush()
    people = []
    for code in ("AAAA1111", "BBBB2222", "CCCC3333"):
        p = Participant(token=f"token-{code}", code=code, experiment_id=experiment.id, stage_index=4, created_at=T0)
        session.add(p)
        people.append(p)
    session.flush()
    p1, p2, p3 = people
    assignments = {
        "p1-rating": Assignment(participant_id=p1.id, run_id=rating.id, position=0, started_at=T0, ends_at=minutes(30)),
        "p1-preference": Assignment(participant_id=p1.id, run_id=preference.id, position=1),
        "p2-rating": Assignment(
            participant_id=p2.id, run_id=rating.id, position=0, started_at=T0, ends_at=minutes(30),
            finished_at=minutes(10),
        ),
        "p2-preference": Assignment(
            participant_id=p2.id, run_id=preference.id, position=1, started_at=minutes(20), ends_at=minutes(50)
        ),
        "p3-rating": Assignment(participant_id=p3.id, run_id=rating.id, position=0, started_at=T0, ends_at=minutes(20)),
    }  # fmt: skip
    session.add_all(assignments.values())
    session.flush()

    add_label(session, rating, p1, at=minutes(1), rating=0, response_ms=1000)
    add_label(session, rating, p1, at=minutes(2), rating=2, response_ms=2000)
    add_label(session, rating, p1, at=minutes(3), rating=2, response_ms=4000)
    add_label(session, rating, p1, at=minutes(4), rating=1, response_ms=9999, undone_at=minutes(4.1))
    add_label(session, rating, p1, at=minutes(-1), rating=1, response_ms=7777, practice=True)
    add_label(session, rating, p1, at=minutes(5), skipped=True, response_ms=5555)
    add_label(session, rating, p2, at=minutes(6), rating=2, response_ms=3000)
    add_label(session, rating, p2, at=minutes(7), rating=2, response_ms=5000)
    for i, preference_value in enumerate([0.0, 1.0, 0.5, None, 0.0]):
        add_label(
            session, preference, p2, at=minutes(21 + i / 2), preference=preference_value,
            cant_tell=preference_value is None, response_ms=2000 + 100 * i,
        )  # fmt: skip
    for _ in range(3):
        add_query(session, rating, status="pending")
    add_query(session, rating, status="served", participant=p1)
    for _ in range(2):
        add_query(session, preference, status="pending")
    latest = add_clip(session, rating, env_step=9_990)

    # Out of step order on purpose: series come back sorted by step.
    for step, values in [
        (200, {"reward_accuracy": 0.75, "reward_loss": 0.6, "labels_used": 5}),
        (100, {"reward_accuracy": 0.5, "reward_loss": 0.9, "labels_used": 3}),
        (150, {"true_episode_return": 20.5}),
        (50, {"true_episode_return": -10.0}),
    ]:
        session.add_all(Metric(run_id=rating.id, step=step, name=k, value=v, created_at=T0) for k, v in values.items())
    session.commit()
    return Board(
        experiment.id, rating.id, preference.id, p1.id, p2.id, p3.id, latest.id,
        {k: a.id for k, a in assignments.items()},
    )  # fmt: skip


@pytest.fixture
def board(session_factory: sessionmaker[Session]) -> Board:
    with session_factory() as session:
        return build_study(session)


@pytest.fixture
def built(session_factory: sessionmaker[Session], board: Board) -> Iterator[dashboard.Dashboard]:
    with session_factory() as session:
        yield dashboard.build(session, experiment_id=board.experiment_id, now=NOW)


# --- the numbers ------------------------------------------------------------------------------


def test_labels_per_minute_per_participant_and_condition(built: dashboard.Dashboard, board: Board) -> None:
    rates = {a.assignment_id: a for a in built.rates}
    p1 = rates[board.assignments["p1-rating"]]
    assert (p1.participant_code, p1.condition, p1.state) == ("AAAA1111", "rating-3", "labelling")
    assert (p1.labels, p1.skipped, p1.active_minutes) == (3, 1, 25.0)  # undone and practice left out
    assert p1.per_minute == pytest.approx(3 / 25)
    assert p1.active_until == NOW

    p2 = rates[board.assignments["p2-rating"]]
    assert (p2.labels, p2.active_minutes, p2.state, p2.active_until) == (2, 10.0, "finished", minutes(10))
    assert p2.per_minute == pytest.approx(0.2)

    p2_pref = rates[board.assignments["p2-preference"]]
    assert (p2_pref.condition, p2_pref.labels, p2_pref.active_minutes) == ("preference", 5, 5.0)  # can't tell counts
    assert p2_pref.per_minute == pytest.approx(1.0)

    p3 = rates[board.assignments["p3-rating"]]
    assert (p3.labels, p3.active_minutes, p3.state, p3.per_minute) == (0, 20.0, "time up", 0.0)

    waiting = rates[board.assignments["p1-preference"]]
    assert (waiting.state, waiting.active_minutes, waiting.per_minute, waiting.active_until) == (
        "not started", 0.0, None, None,
    )  # fmt: skip


def test_a_participants_labels_are_counted_as_their_own_counter_counts_them(
    session_factory: sessionmaker[Session], board: Board
) -> None:
    # A stored label counts wherever it is shown, whenever it was answered: the server takes a
    # condition's labels only while it is open, so the dashboard filters no time window of its
    # own (one filtering one did not count the open flow's labels at all).
    with session_factory() as session:
        run, p2 = session.get(Run, board.rating_run), session.get(Participant, board.p2)
        assert run is not None and p2 is not None
        add_label(session, run, p2, at=minutes(12), rating=0)  # after P2 finished at T0+10
        session.commit()
        built = dashboard.build(session, experiment_id=board.experiment_id, now=NOW)
        counter = labelling.count_labels(session, participant=p2, run_id=run.id)
    rate = next(a for a in built.rates if a.assignment_id == board.assignments["p2-rating"])
    assert (rate.labels, rate.per_minute) == (counter, 0.3) == (3, 0.3)
    assert built.run(board.rating_run).labels == 6


def test_condition_rates_pool_people_and_average_their_rates(built: dashboard.Dashboard, board: Board) -> None:
    by_run = {c.run_id: c for c in built.conditions}
    rating = by_run[board.rating_run]
    assert (rating.condition, rating.participants, rating.labels, rating.active_minutes) == ("rating-3", 3, 5, 55.0)
    assert rating.per_minute == pytest.approx(5 / 55)
    assert rating.mean_per_minute == pytest.approx((3 / 25 + 0.2 + 0.0) / 3)
    preference = by_run[board.preference_run]
    assert (preference.participants, preference.labels, preference.per_minute) == (1, 5, 1.0)


def test_class_distribution_lists_every_class_with_its_label(built: dashboard.Dashboard, board: Board) -> None:
    r = built.run(board.rating_run)
    assert [(c.index, c.label, c.count) for c in r.classes or []] == [
        (0, "mauvais", 1), (1, "bien", 0), (2, "très bien", 4),
    ]  # fmt: skip
    assert r.preferences is None
    assert (r.labels, r.skipped) == (5, 1)


def test_preference_distribution(built: dashboard.Dashboard, board: Board) -> None:
    r = built.run(board.preference_run)
    assert r.preferences == {"first": 2, "second": 1, "equal": 1, "cant_tell": 1}
    assert r.classes is None


def test_queue_depth_counts_pending_queries(built: dashboard.Dashboard, board: Board) -> None:
    rating, preference = built.run(board.rating_run), built.run(board.preference_run)
    assert rating.queue_depth == 3
    assert rating.queue == {"pending": 3, "served": 1, "answered": 8}
    assert preference.queue_depth == 2


def test_median_response_time(built: dashboard.Dashboard, board: Board) -> None:
    rates = {a.assignment_id: a for a in built.rates}
    assert rates[board.assignments["p1-rating"]].median_response_ms == 2000  # of 1000, 2000, 4000
    assert rates[board.assignments["p2-rating"]].median_response_ms == 4000  # mean of the middle two
    assert rates[board.assignments["p3-rating"]].median_response_ms is None
    assert built.run(board.rating_run).median_response_ms == 3000
    assert built.run(board.preference_run).median_response_ms == 2200


def test_metric_series_and_latest_values(
    session_factory: sessionmaker[Session], built: dashboard.Dashboard, board: Board
) -> None:
    with session_factory() as session:
        series = dashboard.metric_series(
            session, run_id=board.rating_run, names=[*REWARD_METRICS, MetricName.TRUE_EPISODE_RETURN]
        )
    assert series == {
        "reward_accuracy": [(100, 0.5), (200, 0.75)],
        "reward_loss": [(100, 0.9), (200, 0.6)],
        "labels_used": [(100, 3.0), (200, 5.0)],
        "true_episode_return": [(50, -10.0), (150, 20.5)],
    }
    latest = built.run(board.rating_run).latest
    assert latest == {"reward_accuracy": 0.75, "reward_loss": 0.6, "labels_used": 5.0, "true_episode_return": 20.5}
    assert built.run(board.preference_run).latest == {}


def test_progress_final_clip_and_liveness(built: dashboard.Dashboard, board: Board) -> None:
    rating, preference = built.run(board.rating_run), built.run(board.preference_run)
    assert (rating.progress, preference.progress) == (1.0, 0.25)
    assert rating.latest_clip_id == board.latest_clip  # the run is done: its newest clip
    assert preference.latest_clip_id is None  # still running
    assert built.live  # the preference run trains and P2 labels


def test_formatted_fields_and_plot_urls(built: dashboard.Dashboard, board: Board) -> None:
    fields = dashboard.fields(built)
    r, a = f"run-{board.rating_run}", f"a-{board.assignments['p1-rating']}"
    assert fields[f"{r}-steps"] == "10,000 / 10,000"
    assert fields[f"{r}-accuracy"] == "75%"
    assert fields[f"{r}-class-1"] == "0"
    assert fields[f"{r}-median"] == "3.00 s"
    assert fields[f"run-{board.preference_run}-pref-cant_tell"] == "1"
    assert (fields[f"{a}-rate"], fields[f"{a}-minutes"], fields[f"{a}-state"]) == ("0.1", "25.0", "labelling")
    plots = dashboard.plots(built)
    assert re.fullmatch(rf"/runs/{board.rating_run}/plots/feedback\.svg\?v=\w+", plots[f"{r}-feedback"])
    assert set(plots) == {
        "labels_per_minute",
        *(f"run-{i}-{name}" for i in (board.rating_run, board.preference_run)
          for name in ("feedback", "reward_model", "return")),
    }  # fmt: skip


def test_one_run_only(session_factory: sessionmaker[Session], board: Board) -> None:
    with session_factory() as session:
        built = dashboard.build(session, experiment_id=board.experiment_id, now=NOW, run_id=board.preference_run)
    assert [r.run.id for r in built.runs] == [board.preference_run]
    assert {a.run_id for a in built.rates} == {board.preference_run}


def test_a_new_label_changes_the_plot_version(session_factory: sessionmaker[Session], board: Board) -> None:
    with session_factory() as session:
        before = dashboard.plots(dashboard.build(session, experiment_id=board.experiment_id, now=NOW))
        run, p1 = session.get(Run, board.rating_run), session.get(Participant, board.p1)
        assert run is not None and p1 is not None
        add_label(session, run, p1, at=minutes(24), rating=1)
        session.commit()
        after = dashboard.plots(dashboard.build(session, experiment_id=board.experiment_id, now=NOW))
    key = f"run-{board.rating_run}-feedback"
    assert before[key] != after[key]
    assert before[f"run-{board.rating_run}-reward_model"] == after[f"run-{board.rating_run}-reward_model"]


def _count_statements(session: Session, experiment_id: int) -> int:
    statements = []
    engine = session.get_bind()
    listener = lambda *args: statements.append(args[2])  # noqa: E731
    event.listen(engine, "before_cursor_execute", listener)
    try:
        dashboard.build(session, experiment_id=experiment_id, now=NOW)
    finally:
        event.remove(engine, "before_cursor_execute", listener)
    return len(statements)


def test_queries_do_not_grow_with_labels_or_people(session_factory: sessionmaker[Session], board: Board) -> None:
    """Every number is one aggregate query for the whole experiment, however many rows there are."""
    with session_factory() as session:
        before = _count_statements(session, board.experiment_id)
        run = session.get(Run, board.rating_run)
        assert run is not None
        for i in range(20):
            p = Participant(token=f"t{i}", code=f"X{i:07d}", experiment_id=board.experiment_id, created_at=T0)
            session.add(p)
            session.flush()
            session.add(Assignment(participant_id=p.id, run_id=run.id, position=0, started_at=T0))
            for j in range(5):
                add_label(session, run, p, at=minutes(j + 1), rating=j % 3)
        session.commit()
        session.expire_all()
        assert _count_statements(session, board.experiment_id) == before


def test_ten_thousand_labels_stay_fast(session_factory: sessionmaker[Session], board: Board) -> None:
    with session_factory() as session:
        run = session.get(Run, board.rating_run)
        assert run is not None
        query_id = add_query(session, run).id
        people = []
        for i in range(20):
            p = Participant(token=f"t{i}", code=f"Y{i:07d}", experiment_id=board.experiment_id, created_at=T0)
            session.add(p)
            people.append(p)
        session.flush()
        session.add_all(Assignment(participant_id=p.id, run_id=run.id, position=0, started_at=T0) for p in people)
        session.execute(
            Label.__table__.insert(),
            [
                {
                    "client_id": f"bulk{i}", "query_id": query_id, "participant_id": people[i % 20].id,
                    "run_id": run.id, "rating": i % 3, "cant_tell": False, "skipped": False, "practice": False,
                    "answered_at": T0 + timedelta(seconds=i / 10), "response_ms": float(i % 997),
                }
                for i in range(10_000)
            ],
        )  # fmt: skip
        session.commit()
        start = time.perf_counter()
        built = dashboard.build(session, experiment_id=board.experiment_id, now=NOW)
        elapsed = time.perf_counter() - start
    assert built.run(board.rating_run).labels == 10_005
    print(f"dashboard.build with 10k labels: {elapsed * 1000:.0f} ms")
    assert elapsed < 3.0, f"dashboard took {elapsed:.2f} s for 10k labels"


# --- the routes -------------------------------------------------------------------------------




def _plot_urls(html: str) -> list[str]:
    return [url.replace("&amp;", "&") for url in re.findall(r'<img class="plot" src="([^"]+)"', html)]


def test_experiment_dashboard_page_shows_numbers_and_plots(researcher_client: TestClient, board: Board) -> None:
    response = researcher_client.get(f"/experiments/{board.experiment_id}/dashboard")
    assert response.status_code == 200, response.text
    html = response.text
    assert 'src="/static/dashboard.js"' in html and "<script>" not in html  # no inline script
    assert f'data-dashboard="/api/experiments/{board.experiment_id}/dashboard"' in html
    assert "très bien" in html and "AAAA1111" in html
    assert f'data-key="run-{board.rating_run}-queue">3<' in html
    urls = _plot_urls(html)
    assert len(urls) == 7  # labels per minute + 3 per run
    for url in urls:
        plot = researcher_client.get(url)
        assert plot.status_code == 200, url
        assert plot.headers["content-type"] == "image/svg+xml"
        assert "<svg" in plot.text
    feedback = researcher_client.get(f"/runs/{board.rating_run}/plots/feedback.svg").text
    assert "très bien" in feedback  # text stays text


def test_run_page_shows_the_final_policy_video_of_a_finished_run(researcher_client: TestClient, board: Board) -> None:
    html = researcher_client.get(f"/runs/{board.rating_run}").text
    url = researcher_clip_url(researcher_client.app.state.clip_url_key, board.latest_clip)  # type: ignore[attr-defined]
    assert f'src="{url}"' in html
    assert researcher_client.get(url).status_code == 200  # the researcher's login is all it needs
    assert "finished policy" in html
    assert len(_plot_urls(html)) == 3
    running = researcher_client.get(f"/runs/{board.preference_run}")
    assert running.status_code == 200
    assert "/clips/" not in running.text  # not done: no final video yet


def test_summary_json(researcher_client: TestClient, board: Board) -> None:
    body = researcher_client.get(f"/api/experiments/{board.experiment_id}/dashboard").json()
    assert body["live"] is True
    assert {r["id"]: r["queue_depth"] for r in body["runs"]} == {board.rating_run: 3, board.preference_run: 2}
    rating = next(r for r in body["runs"] if r["id"] == board.rating_run)
    assert [c["count"] for c in rating["classes"]] == [1, 0, 4]
    assert body["fields"][f"run-{board.rating_run}-labels"] == "5"
    assert body["progress"][f"run-{board.preference_run}-progress"] == 0.25
    page = researcher_client.get(f"/experiments/{board.experiment_id}/dashboard").text
    assert f'data-layout="{body["layout"]}"' in page  # the page does not reload for nothing
    run_body = researcher_client.get(f"/api/runs/{board.preference_run}/dashboard").json()
    assert [r["id"] for r in run_body["runs"]] == [board.preference_run]


def test_no_ground_truth_plot_where_it_means_nothing(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    with session_factory() as session:
        other = build_study(session, ground_truth=False)
    html = researcher_client.get(f"/experiments/{other.experiment_id}/dashboard").text
    assert "/plots/return.svg" not in html
    assert researcher_client.get(f"/runs/{other.rating_run}/plots/return.svg").status_code == 404


def test_an_experiment_without_runs_or_people(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    with session_factory() as session:
        experiment = Experiment(name="empty", env_id="HalfCheetah-v5", conditions=[], created_at=T0)
        session.add(experiment)
        session.commit()
        experiment_id = experiment.id
    page = researcher_client.get(f"/experiments/{experiment_id}/dashboard")
    assert page.status_code == 200
    assert "No runs yet" in page.text
    body = researcher_client.get(f"/api/experiments/{experiment_id}/dashboard").json()
    assert (body["runs"], body["assignments"], body["live"]) == ([], [], False)
    plot = researcher_client.get(f"/experiments/{experiment_id}/plots/labels_per_minute.svg")
    assert plot.status_code == 200 and "nobody has started labelling yet" in plot.text


def test_unknown_things_are_404(researcher_client: TestClient, board: Board) -> None:
    assert researcher_client.get("/experiments/999/dashboard").status_code == 404
    assert researcher_client.get("/runs/999").status_code == 404
    assert researcher_client.get("/api/runs/999/dashboard").status_code == 404
    assert researcher_client.get(f"/runs/{board.rating_run}/plots/nope.svg").status_code == 404


@pytest.mark.parametrize(
    "path",
    [
        "/experiments/{e}/dashboard",
        "/runs/{r}",
        "/experiments/{e}/plots/labels_per_minute.svg",
        "/runs/{r}/plots/feedback.svg",
    ],
)
def test_pages_redirect_anonymous_visitors_to_login(client: TestClient, board: Board, path: str) -> None:
    response = client.get(path.format(e=board.experiment_id, r=board.rating_run), follow_redirects=False)
    assert response.status_code == 303
    assert response.headers["location"].startswith("/login?next=")


@pytest.mark.parametrize("path", ["/api/experiments/{e}/dashboard", "/api/runs/{r}/dashboard"])
def test_summary_refuses_anonymous_requests(client: TestClient, board: Board, path: str) -> None:
    response = client.get(path.format(e=board.experiment_id, r=board.rating_run), follow_redirects=False)
    assert response.status_code == 401


def test_every_dashboard_and_export_route_requires_login(client: TestClient, board: Board) -> None:
    checked = 0
    for router in (dashboard_routes.router, export_routes.router):
        for route in router.routes:
            assert isinstance(route, APIRoute)
            path = route.path.replace("{experiment_id}", str(board.experiment_id)).replace(
                "{run_id}", str(board.rating_run)
            )
            path = path.replace("{table}", "labels").replace("{name}", "feedback")
            response = client.get(path, follow_redirects=False, headers={"accept": "text/html"})
            # Downloads (the API's JSON, the CSV and zip exports) answer 401; pages go to the login.
            if path.startswith("/api/") or router is export_routes.router:
                assert response.status_code == 401, path
            else:
                assert response.status_code == 303 and response.headers["location"].startswith("/login"), path
            checked += 1
    assert checked == 9  # 6 dashboard routes; labels.csv, export.zip and dataset.zip
