"""Numbers for the researcher's live dashboard, each aggregated in SQL.

Every figure counts labels that were given for real, and skips apart from them, as
app.vocabulary defines them; a condition's state and active time are app.vocabulary's too. The number of queries does not grow with the number of labels,
participants or runs: one GROUP BY per quantity for the whole experiment (or one run).
"""

from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import ColumnElement, case, func, select
from sqlalchemy.orm import Session

from app.errors import NotFound
from app.models import (
    Assignment,
    Clip,
    Experiment,
    Label,
    Metric,
    Participant,
    QueryStatus,
    Run,
    RunStatus,
    Segment,
    class_count,
)
from app.models import Query as QueryRow
from app.participants.capacity import Capacity, capacity
from app.participants.flow import left_as
from app.raters.agreement import Agreement
from app.raters.attention import AttentionResult
from app.raters.attention import results as attention_results
from app.raters.repeats import Consistency, consistency_rows
from app.runs.service import HeldRun, held_runs, release_orphans
from app.vocabulary import (
    PREFERENCE,
    RATING,
    EarlyEnd,
    MetricName,
    active_time,
    answered,
    condition_name,
    count_given,
    count_skips,
    given,
)

PREFERENCE_ANSWERS = ("first", "second", "equal", "cant_tell")
PREFERENCE_TITLES = {"first": "first", "second": "second", "equal": "equal", "cant_tell": "can't tell"}


@dataclass(frozen=True)
class ClassCount:
    index: int
    label: str
    count: int


@dataclass(frozen=True)
class AssignmentRate:
    """One participant's labelling speed in one condition."""

    assignment_id: int
    participant_id: int
    participant_code: str
    stage_index: int
    run_id: int
    condition: str
    position: int
    started_at: datetime | None
    active_until: datetime | None  # min(now, ends_at, finished_at); None if not started
    active_minutes: float
    labels: int
    skipped: int
    per_minute: float | None  # None while no time has passed
    median_response_ms: float | None
    state: str  # "not started", "labelling", "time up", "finished"
    pauses: int = 0  # times the condition's clock stood still for want of clips (app.participants.clock)
    paused_minutes: float = 0.0
    external_id: str | None = None  # the recruiting platform's id (self-enrolled)
    left: str | None = None  # "declined" or "turned away (full)": they left the study early (LEFT_WORDS)
    ended_early: EarlyEnd | None = None  # cut short, and why (sessions.csv's ended_early)


@dataclass(frozen=True)
class ConditionRate:
    """Labelling speed of everyone in one run (= one condition)."""

    run_id: int
    condition: str
    participants: int  # who started
    labels: int
    active_minutes: float
    per_minute: float | None  # all labels over all active minutes
    mean_per_minute: float | None  # mean of the participants' own rates


@dataclass(frozen=True)
class RunDashboard:
    run: Run
    condition: str
    labels: int
    skipped: int
    queue: dict[str, int]  # query status -> count (pending = queue depth)
    classes: list[ClassCount] | None  # rating runs, every class including empty ones
    preferences: dict[str, int] | None  # preference runs: first/second/equal/cant_tell
    median_response_ms: float | None
    latest: dict[str, float]  # metric name -> value at the highest step
    metrics_version: str  # changes whenever a metric is added
    latest_clip_id: int | None  # finished runs: the newest stored clip

    @property
    def queue_depth(self) -> int:
        return self.queue.get(QueryStatus.pending.value, 0)

    @property
    def progress(self) -> float:
        return min(1.0, self.run.env_steps / self.run.total_steps) if self.run.total_steps else 0.0


@dataclass(frozen=True)
class Dashboard:
    experiment: Experiment
    runs: list[RunDashboard]
    rates: list[AssignmentRate]
    conditions: list[ConditionRate]
    generated_at: datetime
    participants: int = 0
    # Per assignment, with re-shown clips on (the experiment's repeat_share): test–retest agreement.
    consistency: tuple[Consistency, ...] = ()
    # Per participant, with attention checks on (the experiment's attention_share): checks passed.
    attention: tuple[AttentionResult, ...] = ()
    # Workers alive, the runs they train, who labels and who waits for clips (app.participants.capacity).
    capacity: Capacity | None = None
    # Every run a live worker holds, of any experiment, archived ones included (app.runs.service).
    held: tuple[HeldRun, ...] = ()

    @property
    def platform_ids(self) -> bool:
        """Someone came through the enrolment link: the per-participant table names their platform id."""
        return any(a.external_id is not None for a in self.rates)

    @property
    def live(self) -> bool:
        """Something may still change: a run trains or waits, or someone is labelling."""
        active = {RunStatus.queued.value, RunStatus.running.value}
        return any(r.run.status in active for r in self.runs) or any(r.state == "labelling" for r in self.rates)

    def run(self, run_id: int) -> RunDashboard:
        for r in self.runs:
            if r.run.id == run_id:
                return r
        raise NotFound(f"unknown run {run_id}")


def _run_filter(experiment_id: int, run_id: int | None) -> list[ColumnElement[bool]]:
    where = [Run.experiment_id == experiment_id]
    if run_id is not None:
        where.append(Run.id == run_id)
    return where


def get_experiment(session: Session, *, experiment_id: int) -> Experiment:
    experiment = session.get(Experiment, experiment_id)
    if experiment is None:
        raise NotFound(f"unknown experiment {experiment_id}")
    return experiment


def get_run(session: Session, *, run_id: int) -> Run:
    run = session.get(Run, run_id)
    if run is None:
        raise NotFound(f"unknown run {run_id}")
    return run


def median_response_ms(
    session: Session, *, group_by: Sequence[Any], where: Iterable[ColumnElement[bool]]
) -> dict[tuple[Any, ...], float]:
    """Median `Label.response_ms` per group, in SQL (window functions; SQLite >= 3.25, Postgres).

    The median is the middle value, or the mean of the two middle values: rows numbered
    (n + 1) // 2 through (n + 2) // 2 within their group.
    """
    partition = list(group_by)
    ranked = (
        select(
            *partition,
            Label.response_ms.label("value"),
            func.row_number().over(partition_by=partition, order_by=Label.response_ms).label("rank"),
            func.count().over(partition_by=partition).label("n"),
        )
        .where(*where, Label.response_ms.is_not(None))
        .subquery()
    )
    keys = [ranked.c[c.key] for c in partition]
    rows = session.execute(
        select(*keys, func.avg(ranked.c.value))
        .where(ranked.c.rank >= (ranked.c.n + 1) // 2, ranked.c.rank <= (ranked.c.n + 2) // 2)
        .group_by(*keys)
    )
    return {tuple(row[:-1]): float(row[-1]) for row in rows}


def _label_counts(session: Session, where: list[ColumnElement[bool]]) -> dict[tuple[int, int], tuple[int, int]]:
    """(participant id, run id) -> (labels, skips). The server takes a condition's labels only
    inside its active window (app.participants.flow.labelling_target), so no window filter here:
    these are the participant's counter's numbers."""
    rows = session.execute(
        select(Label.participant_id, Label.run_id, count_given(), count_skips())
        .join(Run, Run.id == Label.run_id)
        .where(*where, *answered())
        .group_by(Label.participant_id, Label.run_id)
    )
    return {(p, r): (int(n or 0), int(s or 0)) for p, r, n, s in rows}


# How the dashboard names who left the study early (app.participants.flow.left_as), in the Stage column.
LEFT_WORDS = {"declined": "declined", "full": "turned away (full)"}


def labelling_rates(
    session: Session, *, experiment_id: int, now: datetime, run_id: int | None = None
) -> list[AssignmentRate]:
    """Labels per minute per participant and condition, over each condition's active time
    (app.vocabulary.active_time: from its start to the earliest of now, its end and its finish)."""
    where = _run_filter(experiment_id, run_id)
    counts = _label_counts(session, where)
    medians = median_response_ms(
        session,
        group_by=[Label.participant_id, Label.run_id],
        where=[Label.run_id.in_(select(Run.id).where(*where)), *given()],
    )
    rows = session.execute(
        select(
            Assignment, Participant.code, Participant.stage_index, Run.feedback_kind, Run.class_labels,
            Participant.external_id, Participant.declined_at, Participant.turned_away_at,
        )
        .join(Participant, Participant.id == Assignment.participant_id)
        .join(Run, Run.id == Assignment.run_id)
        .where(*where)
        .order_by(Participant.id, Assignment.position)
    )
    rates = []
    for assignment, code, stage_index, kind, class_labels, external_id, declined_at, turned_away_at in rows:
        labels, skipped = counts.get((assignment.participant_id, assignment.run_id), (0, 0))
        active = active_time(
            started_at=assignment.started_at, ends_at=assignment.ends_at, finished_at=assignment.finished_at, now=now,
            paused_s=assignment.paused_s or 0.0, paused_since=assignment.paused_since,
        )
        rates.append(
            AssignmentRate(
                assignment_id=assignment.id,
                participant_id=assignment.participant_id,
                participant_code=code,
                stage_index=stage_index,
                run_id=assignment.run_id,
                condition=condition_name(kind, class_count(kind, class_labels)),
                position=assignment.position,
                started_at=assignment.started_at,
                active_until=active.until,
                active_minutes=active.minutes,
                labels=labels,
                skipped=skipped,
                per_minute=active.labels_per_minute(labels),
                median_response_ms=medians.get((assignment.participant_id, assignment.run_id)),
                state=active.state.value,
                pauses=assignment.pauses or 0,
                paused_minutes=active.paused_minutes,
                external_id=external_id,
                left=LEFT_WORDS.get(left_as(declined_at=declined_at, turned_away_at=turned_away_at) or ""),
                ended_early=EarlyEnd(assignment.ended_early) if assignment.ended_early is not None else None,
            )
        )
    return rates


def condition_rates(runs: Sequence[Run], rates: Sequence[AssignmentRate]) -> list[ConditionRate]:
    """Per run: everyone's labels over everyone's minutes, and the mean of the people's rates."""
    by_run: dict[int, list[AssignmentRate]] = defaultdict(list)
    for rate in rates:
        if rate.started_at is not None:
            by_run[rate.run_id].append(rate)
    result = []
    for run in runs:
        started = by_run.get(run.id, [])
        labels = sum(r.labels for r in started)
        minutes = sum(r.active_minutes for r in started)
        own = [r.per_minute for r in started if r.per_minute is not None]
        result.append(
            ConditionRate(
                run_id=run.id,
                condition=condition_name(run.feedback_kind, run.n_classes),
                participants=len(started),
                labels=labels,
                active_minutes=minutes,
                per_minute=labels / minutes if minutes > 0 else None,
                mean_per_minute=sum(own) / len(own) if own else None,
            )
        )
    return result


def class_distributions(session: Session, runs: Sequence[Run]) -> dict[int, list[ClassCount]]:
    """Ratings per class for each rating run, every class listed (empty ones with 0)."""
    rating_runs = [r for r in runs if r.feedback_kind == RATING]
    if not rating_runs:
        return {}
    rows = session.execute(
        select(Label.run_id, Label.rating, func.count(Label.id))
        .where(
            Label.run_id.in_([r.id for r in rating_runs]),
            Label.rating.is_not(None),
            *given(),
        )
        .group_by(Label.run_id, Label.rating)
    )
    counts = {(run_id, rating): n for run_id, rating, n in rows}
    result = {}
    for run in rating_runs:
        result[run.id] = [ClassCount(i, label, counts.get((run.id, i), 0)) for i, label in enumerate(run.class_labels)]
    return result


def preference_distributions(session: Session, runs: Sequence[Run]) -> dict[int, dict[str, int]]:
    """Preference answers per run: first (0), second (1), equal (0.5), can't tell."""
    preference_runs = [r for r in runs if r.feedback_kind == PREFERENCE]
    if not preference_runs:
        return {}
    answer = case(
        (Label.cant_tell.is_(True), "cant_tell"),
        (Label.preference == 0, "first"),
        (Label.preference == 1, "second"),
        (Label.preference == 0.5, "equal"),
        else_="other",
    ).label("answer")
    rows = session.execute(
        select(Label.run_id, answer, func.count(Label.id))
        .where(Label.run_id.in_([r.id for r in preference_runs]), *given())
        .group_by(Label.run_id, answer)
    )
    result = {r.id: dict.fromkeys(PREFERENCE_ANSWERS, 0) for r in preference_runs}
    for run_id, key, n in rows:
        if key in result[run_id]:
            result[run_id][key] = n
    return result


def queue_counts(session: Session, run_ids: Sequence[int]) -> dict[int, dict[str, int]]:
    """Queries per status for each run: pending is the queue depth."""
    result = {i: {s.value: 0 for s in QueryStatus} for i in run_ids}
    rows = session.execute(
        select(QueryRow.run_id, QueryRow.status, func.count(QueryRow.id))
        .where(QueryRow.run_id.in_(run_ids))
        .group_by(QueryRow.run_id, QueryRow.status)
    )
    for run_id, status, n in rows:
        result[run_id][status] = n
    return result


def latest_metrics(session: Session, run_ids: Sequence[int]) -> dict[int, dict[str, float]]:
    """Each run's metrics at their highest step (the newest row among equal steps)."""
    ranked = (
        select(
            Metric.run_id,
            Metric.name,
            Metric.value,
            func.row_number()
            .over(partition_by=[Metric.run_id, Metric.name], order_by=[Metric.step.desc(), Metric.id.desc()])
            .label("rank"),
        )
        .where(Metric.run_id.in_(run_ids))
        .subquery()
    )
    result: dict[int, dict[str, float]] = {i: {} for i in run_ids}
    for run_id, name, value in session.execute(
        select(ranked.c.run_id, ranked.c.name, ranked.c.value).where(ranked.c.rank == 1)
    ):
        result[run_id][name] = value
    return result


def metric_versions(session: Session, run_ids: Sequence[int]) -> dict[int, str]:
    """A token per run that changes when a metric row is added (count and newest id)."""
    rows = session.execute(
        select(Metric.run_id, func.count(Metric.id), func.max(Metric.id))
        .where(Metric.run_id.in_(run_ids))
        .group_by(Metric.run_id)
    )
    versions = {i: "0-0" for i in run_ids}
    for run_id, n, newest in rows:
        versions[run_id] = f"{n}-{newest}"
    return versions


def latest_clip_ids(session: Session, run_ids: Sequence[int]) -> dict[int, int]:
    """The newest stored clip of each run (by clip id), without loading any video: for a
    finished run, the trainer's video of its final policy."""
    if not run_ids:
        return {}
    rows = session.execute(
        select(Segment.run_id, func.max(Clip.id))
        .join(Segment, Segment.id == Clip.segment_id)
        .where(Segment.run_id.in_(run_ids))
        .group_by(Segment.run_id)
    )
    return {run_id: clip_id for run_id, clip_id in rows}


def metric_series(
    session: Session, *, run_id: int, names: Sequence[str]
) -> dict[str, list[tuple[int, float]]]:
    """(step, value) pairs per metric name, in step order."""
    series: dict[str, list[tuple[int, float]]] = {name: [] for name in names}
    rows = session.execute(
        select(Metric.name, Metric.step, Metric.value)
        .where(Metric.run_id == run_id, Metric.name.in_(names))
        .order_by(Metric.step, Metric.id)
    )
    for name, step, value in rows:
        series[name].append((step, value))
    return series


def build(session: Session, *, experiment_id: int, now: datetime, run_id: int | None = None) -> Dashboard:
    """Everything the dashboard shows, for an experiment or for one of its runs."""
    experiment = get_experiment(session, experiment_id=experiment_id)
    release_orphans(session, now=now)  # a dead worker's run does not read "running"
    runs = list(session.scalars(select(Run).where(*_run_filter(experiment_id, run_id)).order_by(Run.id)))
    run_ids = [r.id for r in runs]
    rates = labelling_rates(session, experiment_id=experiment_id, now=now, run_id=run_id)

    counts: dict[int, list[int]] = defaultdict(lambda: [0, 0])
    for run_id_, labels, skipped in session.execute(
        select(Label.run_id, count_given(), count_skips())
        .where(Label.run_id.in_(run_ids), *answered())
        .group_by(Label.run_id)
    ):
        counts[run_id_] = [int(labels or 0), int(skipped or 0)]

    medians = median_response_ms(
        session, group_by=[Label.run_id], where=[Label.run_id.in_(run_ids), *given()]
    )
    classes = class_distributions(session, runs)
    preferences = preference_distributions(session, runs)
    queues = queue_counts(session, run_ids)
    latest = latest_metrics(session, run_ids)
    versions = metric_versions(session, run_ids)
    clips = latest_clip_ids(session, [r.id for r in runs if r.status == RunStatus.done.value])
    run_dashboards = [
        RunDashboard(
            run=run,
            condition=condition_name(run.feedback_kind, run.n_classes),
            labels=counts[run.id][0],
            skipped=counts[run.id][1],
            queue=queues[run.id],
            classes=classes.get(run.id),
            preferences=preferences.get(run.id),
            median_response_ms=medians.get((run.id,)),
            latest=latest[run.id],
            metrics_version=versions[run.id],
            latest_clip_id=clips.get(run.id),
        )
        for run in runs
    ]
    participants = session.scalar(
        select(func.count(Participant.id)).where(Participant.experiment_id == experiment_id)
    )
    return Dashboard(
        experiment=experiment,
        runs=run_dashboards,
        rates=rates,
        conditions=condition_rates(runs, rates),
        generated_at=now,
        participants=participants or 0,
        consistency=tuple(consistency_rows(session, experiment_id=experiment_id, run_id=run_id))
        if experiment.repeat_share
        else (),
        attention=tuple(attention_results(session, experiment=experiment))
        if experiment.attention_share and run_id is None
        else (),
        capacity=capacity(session, now=now, experiment_id=experiment_id),
        held=tuple(held_runs(session, now=now)),
    )


# --- what the page shows and the JSON summary repeats ----------------------------------------


def _fmt_int(n: int) -> str:
    return f"{n:,}"


def _fmt(value: float | None, spec: str = ".1f", suffix: str = "") -> str:
    return "–" if value is None else f"{value:{spec}}{suffix}"


def _fmt_percent(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.0f}%"


def _fmt_ms(value: float | None) -> str:
    if value is None:
        return "–"
    return f"{value / 1000:.2f} s" if value >= 1000 else f"{value:.0f} ms"


def _version(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()[:12]


def fields(dashboard: Dashboard) -> dict[str, str]:
    """Every number on the page, formatted, by the `data-key` of the element that shows it."""
    out: dict[str, str] = {"generated-at": dashboard.generated_at.strftime("%H:%M:%S UTC")}
    out["participants"] = _fmt_int(dashboard.participants)
    if dashboard.capacity is not None:
        c = dashboard.capacity
        out["workers-alive"] = _fmt_int(c.alive)
        out["training"] = ", ".join(str(r) for r in c.training) or "none"
        out["labelling"] = _fmt_int(len(c.labelling))
        out["waiting"] = _fmt_int(len(c.waiting))
        out["capacity-warning"] = c.warning or ""
        out["held-runs"] = " · ".join(h.describe() for h in dashboard.held) or "none"
    for r in dashboard.runs:
        p = f"run-{r.run.id}"
        out[f"{p}-status"] = r.run.status
        out[f"{p}-steps"] = f"{_fmt_int(r.run.env_steps)} / {_fmt_int(r.run.total_steps)}"
        out[f"{p}-progress"] = f"{100 * r.progress:.1f}%"
        out[f"{p}-labels"] = _fmt_int(r.labels)
        out[f"{p}-skipped"] = _fmt_int(r.skipped)
        out[f"{p}-queue"] = _fmt_int(r.queue_depth)
        out[f"{p}-served"] = _fmt_int(r.queue.get(QueryStatus.served.value, 0))
        out[f"{p}-median"] = _fmt_ms(r.median_response_ms)
        out[f"{p}-accuracy"] = _fmt_percent(r.latest.get(MetricName.REWARD_ACCURACY))
        out[f"{p}-loss"] = _fmt(r.latest.get(MetricName.REWARD_LOSS), ".3f")
        out[f"{p}-labels-used"] = _fmt(r.latest.get(MetricName.LABELS_USED), ".0f")
        out[f"{p}-return"] = _fmt(r.latest.get(MetricName.TRUE_EPISODE_RETURN))
        for c in r.classes or []:
            out[f"{p}-class-{c.index}"] = _fmt_int(c.count)
        for key, n in (r.preferences or {}).items():
            out[f"{p}-pref-{key}"] = _fmt_int(n)
    for c in dashboard.conditions:
        p = f"cond-{c.run_id}"
        out[f"{p}-participants"] = _fmt_int(c.participants)
        out[f"{p}-labels"] = _fmt_int(c.labels)
        out[f"{p}-minutes"] = _fmt(c.active_minutes)
        out[f"{p}-rate"] = _fmt(c.per_minute)
        out[f"{p}-mean-rate"] = _fmt(c.mean_per_minute)
    for a in dashboard.rates:
        p = f"a-{a.assignment_id}"
        out[f"{p}-stage"] = a.left or str(a.stage_index)  # a decliner's stage is the last page's: say why
        out[f"{p}-pauses"] = f"{a.pauses} ({a.paused_minutes:.1f} min)" if a.pauses else "0"
        out[f"{p}-state"] = a.state
        out[f"{p}-labels"] = _fmt_int(a.labels)
        out[f"{p}-skipped"] = _fmt_int(a.skipped)
        out[f"{p}-minutes"] = _fmt(a.active_minutes)
        out[f"{p}-rate"] = _fmt(a.per_minute)
        out[f"{p}-median"] = _fmt_ms(a.median_response_ms)
    for c in dashboard.consistency:
        p = f"a-{c.assignment_id}"
        out[f"{p}-repeats-shown"] = _fmt_int(c.repeats_shown)  # the same numbers as consistency.csv
        out[f"{p}-repeats"] = _fmt_int(c.repeats_answered)
        out[f"{p}-consistency"] = format_agreement(c.agreement)
    for r in dashboard.attention:
        p = f"att-{r.participant_id}"
        out[f"{p}-answered"] = _fmt_int(r.answered)
        out[f"{p}-passed"] = _fmt_int(r.passed)
        out[f"{p}-rate"] = _fmt_percent(r.pass_rate)
        out[f"{p}-state"] = "failed" if r.failed else ("–" if r.pass_rate is None or r.threshold is None else "passed")
    return out


def format_agreement(a: Agreement) -> str:
    """A rater's test–retest agreement in a few words: kappa and exact repeats for ratings; the
    same-side share for preferences, with ties and "can't tell" (repeated / pairs) apart."""
    if a.pairs == 0:
        return "–"
    if a.kind == RATING:
        kappa = "–" if a.kappa is None else f"{a.kappa:.2f}"
        return f"κ {kappa} · {_fmt_percent(a.agreement)} same"
    parts = [f"{_fmt_percent(a.agreement)} same side of {a.decisive}" if a.decisive else "no decisive pairs"]
    if a.ties:
        parts.append(f"ties {a.ties_repeated}/{a.ties}")
    if a.cant_tell:
        parts.append(f"can't tell {a.cant_tell_repeated}/{a.cant_tell}")
    return " · ".join(parts)


def progress(dashboard: Dashboard) -> dict[str, float]:
    """Values (0..1) of the page's <progress> bars, by `data-key`."""
    return {f"run-{r.run.id}-progress": round(r.progress, 4) for r in dashboard.runs}


def plot_names(dashboard: Dashboard, run: RunDashboard) -> list[str]:
    """The plots a run has: its answers, the reward model, and the true return where meaningful."""
    names = ["feedback", "reward_model"]
    if dashboard.experiment.ground_truth_meaningful:
        names.append("return")
    return names


def plots(dashboard: Dashboard) -> dict[str, str]:
    """Plot image URLs by `data-plot` key; the ?v= part changes exactly when the picture does."""
    experiment_id = dashboard.experiment.id
    rates = [(a.assignment_id, None if a.per_minute is None else round(a.per_minute, 1)) for a in dashboard.rates]
    out = {
        "labels_per_minute": f"/experiments/{experiment_id}/plots/labels_per_minute.svg?v={_version(rates)}"
    }
    for r in dashboard.runs:
        answers = [c.count for c in r.classes or []] or r.preferences
        versions = {"feedback": _version(answers), "reward_model": r.metrics_version, "return": r.metrics_version}
        for name in plot_names(dashboard, r):
            out[f"run-{r.run.id}-{name}"] = f"/runs/{r.run.id}/plots/{name}.svg?v={versions[name]}"
    return out


def layout(dashboard: Dashboard) -> str:
    """A token for what rows and sections the page has; the page reloads when it changes."""
    return _version(
        [(r.run.id, r.run.status, r.latest_clip_id) for r in dashboard.runs],
        # A condition cut short adds its warning to the participant's row.
        [(a.assignment_id, a.started_at is not None, a.ended_early) for a in dashboard.rates],
        dashboard.experiment.ground_truth_meaningful,
    )


def _iso(value: datetime | None) -> str | None:
    return None if value is None else value.isoformat()


def summary(dashboard: Dashboard) -> dict[str, Any]:
    """The JSON the page re-fetches: the raw numbers, plus the formatted ones by element key."""
    return {
        "experiment_id": dashboard.experiment.id,
        "generated_at": _iso(dashboard.generated_at),
        "live": dashboard.live,
        "layout": layout(dashboard),
        "participants": dashboard.participants,
        "capacity": None
        if dashboard.capacity is None
        else {
            "workers": [
                {"id": w.worker_id, "alive": w.alive, "run_id": w.run_id, "seen_at": _iso(w.seen_at)}
                for w in dashboard.capacity.workers
            ],
            "workers_alive": dashboard.capacity.alive,
            "training": dashboard.capacity.training,
            "labelling": [p.participant_code for p in dashboard.capacity.labelling],
            "waiting": [p.participant_code for p in dashboard.capacity.waiting],
            "warning": dashboard.capacity.warning,
            "held_runs": [
                {"worker": h.worker_id, "run": h.run_id, "status": h.status, "experiment": h.experiment_id,
                 "experiment_name": h.experiment_name, "archived": h.archived}
                for h in dashboard.held
            ],  # fmt: skip
        },
        "runs": [
            {
                "id": r.run.id,
                "condition": r.condition,
                "status": r.run.status,
                "env_steps": r.run.env_steps,
                "total_steps": r.run.total_steps,
                "labels": r.labels,
                "skipped": r.skipped,
                "queue_depth": r.queue_depth,
                "queries": r.queue,
                "classes": None
                if r.classes is None
                else [{"index": c.index, "label": c.label, "count": c.count} for c in r.classes],
                "preferences": r.preferences,
                "median_response_ms": r.median_response_ms,
                "latest_metrics": r.latest,
                "latest_clip_id": r.latest_clip_id,
            }
            for r in dashboard.runs
        ],
        "conditions": [
            {
                "run_id": c.run_id,
                "condition": c.condition,
                "participants": c.participants,
                "labels": c.labels,
                "active_minutes": c.active_minutes,
                "labels_per_minute": c.per_minute,
                "mean_labels_per_minute": c.mean_per_minute,
            }
            for c in dashboard.conditions
        ],
        "assignments": [
            {
                "id": a.assignment_id,
                "participant_code": a.participant_code,
                "stage_index": a.stage_index,
                "run_id": a.run_id,
                "condition": a.condition,
                "position": a.position,
                "state": a.state,
                "started_at": _iso(a.started_at),
                "active_until": _iso(a.active_until),
                "active_minutes": a.active_minutes,
                "labels": a.labels,
                "skipped": a.skipped,
                "labels_per_minute": a.per_minute,
                "median_response_ms": a.median_response_ms,
                "pauses": a.pauses,
                "paused_minutes": a.paused_minutes,
                "external_id": a.external_id,
                "left": a.left,
                "ended_early": None if a.ended_early is None else a.ended_early.value,
            }
            for a in dashboard.rates
        ],
        "consistency": [
            {
                "assignment_id": c.assignment_id,
                "participant_code": c.participant_code,
                "run_id": c.run_id,
                "condition": c.condition,
                "repeats_shown": c.repeats_shown,
                "repeats_answered": c.repeats_answered,
                **{k: v for k, v in vars(c.agreement).items() if k != "kind"},
            }
            for c in dashboard.consistency
        ],
        "attention": [
            {
                "participant_id": r.participant_id,
                "participant_code": r.participant_code,
                "answered": r.answered,
                "passed": r.passed,
                "pass_rate": r.pass_rate,
                "failed": r.failed,
            }
            for r in dashboard.attention
        ],
        "fields": fields(dashboard),
        "progress": progress(dashboard),
        "plots": plots(dashboard),
    }
