"""The researcher's live dashboard: per experiment and per run.

Pages:  GET /experiments/{id}/dashboard, GET /runs/{id}
JSON:   GET /api/experiments/{id}/dashboard, GET /api/runs/{id}/dashboard (what the page re-fetches)
Plots:  GET /experiments/{id}/plots/labels_per_minute.svg, GET /runs/{id}/plots/{name}.svg
        with name one of feedback, reward_model, return

Every route needs a researcher login. The numbers come from app.dashboard.service (SQL
aggregates), the pictures from app.dashboard.plots (matplotlib, SVG).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import HTMLResponse

from app import pages
from app.accounts.auth import ResearcherDep
from app.dashboard import service
from app.dashboard import plots
from app.deps import SessionDep
from app.errors import NotFound
from app.models import utcnow
from app.vocabulary import RATING, REWARD_METRICS, MetricName

router = APIRouter()

REFRESH_S = 5  # while something runs; the script slows down when nothing does
RUN_PLOTS = ("feedback", "reward_model", "return")

# An SVG opened on its own is a document: let it run nothing and load nothing.
_SVG_HEADERS = {
    "Cache-Control": "private, no-cache",
    "X-Content-Type-Options": "nosniff",
    "Content-Security-Policy": "default-src 'none'; style-src 'unsafe-inline'",
}


def _page(request: Request, name: str, board: service.Dashboard, **context: Any) -> HTMLResponse:
    return pages.render(
        request,
        name,
        {
            "board": board,
            "fields": service.fields(board),
            "progress": service.progress(board),
            "plots": service.plots(board),
            "layout": service.layout(board),
            "refresh_s": REFRESH_S,
            **context,
        },
    )


def _svg(text: str) -> Response:
    return Response(content=text, media_type="image/svg+xml", headers=_SVG_HEADERS)


@router.get("/experiments/{experiment_id}/dashboard", response_class=HTMLResponse, include_in_schema=False)
def experiment_dashboard(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherDep
) -> HTMLResponse:
    board = service.build(db, experiment_id=experiment_id, now=utcnow())
    return _page(
        request,
        "researcher/dashboard.html",
        board,
        summary_url=f"/api/experiments/{experiment_id}/dashboard",
    )


@router.get("/runs/{run_id}", response_class=HTMLResponse, include_in_schema=False)
def run_dashboard(run_id: int, request: Request, db: SessionDep, researcher: ResearcherDep) -> HTMLResponse:
    run = service.get_run(db, run_id=run_id)
    board = service.build(db, experiment_id=run.experiment_id, now=utcnow(), run_id=run.id)
    return _page(
        request,
        "researcher/dashboard_run.html",
        board,
        r=board.run(run.id),
        summary_url=f"/api/runs/{run_id}/dashboard",
    )


@router.get("/api/experiments/{experiment_id}/dashboard")
def experiment_summary(experiment_id: int, db: SessionDep, researcher: ResearcherDep) -> dict[str, Any]:
    """The dashboard's numbers: raw (runs, conditions, assignments) and formatted (fields, plots)."""
    return service.summary(service.build(db, experiment_id=experiment_id, now=utcnow()))


@router.get("/api/runs/{run_id}/dashboard")
def run_summary(run_id: int, db: SessionDep, researcher: ResearcherDep) -> dict[str, Any]:
    """The same as the experiment's summary, for one run and the people labelling for it."""
    run = service.get_run(db, run_id=run_id)
    return service.summary(service.build(db, experiment_id=run.experiment_id, now=utcnow(), run_id=run.id))


@router.get("/experiments/{experiment_id}/plots/labels_per_minute.svg", include_in_schema=False)
def labels_per_minute_plot(experiment_id: int, db: SessionDep, researcher: ResearcherDep) -> Response:
    service.get_experiment(db, experiment_id=experiment_id)
    rates = service.labelling_rates(db, experiment_id=experiment_id, now=utcnow())
    return _svg(plots.labels_per_minute(rates))


@router.get("/runs/{run_id}/plots/{name}.svg", include_in_schema=False)
def run_plot(run_id: int, name: str, db: SessionDep, researcher: ResearcherDep) -> Response:
    run = service.get_run(db, run_id=run_id)
    if name == "feedback":
        if run.feedback_kind == RATING:
            return _svg(plots.class_distribution(service.class_distributions(db, [run])[run.id]))
        return _svg(plots.preference_distribution(service.preference_distributions(db, [run])[run.id]))
    if name == "reward_model":
        return _svg(plots.reward_model(service.metric_series(db, run_id=run.id, names=REWARD_METRICS)))
    if name == "return":
        if not run.experiment.ground_truth_meaningful:
            raise NotFound("this experiment's environment reward is not its goal: no ground-truth plot")
        series = service.metric_series(db, run_id=run.id, names=[MetricName.TRUE_EPISODE_RETURN])
        return _svg(plots.true_return(series[MetricName.TRUE_EPISODE_RETURN]))
    raise NotFound(f"unknown plot {name!r}; plots: {', '.join(RUN_PLOTS)}")
