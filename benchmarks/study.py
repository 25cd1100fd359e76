"""The paper's human study, replayed through the product: what does the robot learn from 30 minutes of a person?

    python -m benchmarks.study [--env HalfCheetah-v5] [--condition-minutes 30] [--break-minutes 10]
                               [--total-steps 1000000] [--mistake 0.1] [--quick]

The real web app (`python -m app serve`) and trainer workers (`python -m trainer`, by default
one per run, so nobody waits for clips) run as their own processes on one SQLite database. One experiment in the study flow has the paper's two conditions (White et al. 2024,
§6): rating with n = 2 classes, and preference. Two scripted participants, one per condition
order (the balanced design gives the first participant one order and the second the other),
go through the whole study over the HTTP API with `research.participant_client` at the same
time, as the study page does: start, consent, sample videos, and for each condition a
practice round, the timed condition, the NASA-TLX questionnaire and (between conditions) the
break; then the final comparison and thanks.

They label at the paper's measured pace (docs/study-protocol.md: 14.03 ratings and 8.7
preferences a minute): each clip is fetched and watched for its length, and a label is given
no sooner than one pace interval after the previous one. Their answers come from the
segments' true returns with BPref-style noise (research.teachers; a mistake rate of 0.1 by
default; the rating range measured for the env, docs/teachers.md). Two participants, not one
doing both conditions, because the study is within-subject with balanced orders: each
condition is then seen once first and once second, as in the paper's design.

When both have finished, the workers train every run on to `--total-steps`. Written: the
`## Study replay` section of `--markdown` (between `<!-- study:start -->` and
`<!-- study:end -->`), `<out>/study-runs.csv` (one row per rollout per run) and
`<out>/study-<env>.png`. PPO on the true reward at equal steps comes from the learning
benchmark's `<out>/learning-runs.csv` (condition "true-reward"); if it has no such rows the
output says so.

`--quick` is the test suite's size (20-second conditions, a 6-second break, a few thousand
steps, small networks): it checks the wiring, not the learning.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import math
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import trainer  # noqa: F401  (sets MUJOCO_GL before anything loads mujoco)
from benchmarks.common import QUICK_RENDER, command_line, update_marked_section, wait_for_web_app
from benchmarks.learning.analysis import final_return, mean_se
from benchmarks.learning.report import format_number, format_pm, machine_info
from benchmarks.learning.results import read_runs
from benchmarks.load import _stop
from research.harness import free_port
from research.participant_client import ParticipantApiError, ParticipantClient, ServedQuery, Stage

ROOT = Path(__file__).resolve().parent.parent
SECTION_START, SECTION_END = "<!-- study:start -->", "<!-- study:end -->"
HEADING = "Study replay"

RATINGS_PER_MINUTE = 14.03  # the paper's measured pace (docs/study-protocol.md)
PREFERENCES_PER_MINUTE = 8.7
RATING_CLASSES = 2

RUN_FIELDS = (
    "participant", "order", "condition", "position", "env_steps", "wall_s", "true_return", "episodes",
    "labels_used", "labels_given",
)
QUICK_TRAINER = {
    "ppo": {"preset": "sb3", "n_steps": 512, "batch_size": 256, "n_epochs": 1},
    "reward": {"hidden_size": 32, "n_hidden_layers": 2, "epochs": 5},
    "retrain_idle_s": 0.5,
    "render": QUICK_RENDER,
}


@dataclass(frozen=True)
class Size:
    condition_minutes: float
    break_minutes: float
    practice: int
    total_steps: int
    final_episodes: int
    """Final return: the episode-weighted mean over the last rollouts with episodes, as few as hold this many episodes."""


DEFAULT_SIZE = Size(condition_minutes=30.0, break_minutes=10.0, practice=3, total_steps=1_000_000, final_episodes=10)
QUICK_SIZE = Size(condition_minutes=20 / 60, break_minutes=0.1, practice=1, total_steps=4096, final_episodes=1)


def per_minute(kind: str) -> float:
    return RATINGS_PER_MINUTE if kind == "rating" else PREFERENCES_PER_MINUTE


# ---------------------------------------------------------------------------------------------
# A scripted participant


class Pace:
    """How long to watch a query before answering: its clips' length (the longer of a pair,
    which play side by side), and no less than one pace interval, as a person at the paper's
    labels-a-minute would. The interval counts from when the query is shown: time spent waiting
    for a clip, while the condition's clock stood still, earns no pace (counted from the previous
    answer instead, a wait let the next answers come at once and beat the paper's pace over the
    time clips were on offer)."""

    def __init__(self, participant: ParticipantClient, session_factory: Any, labels_per_minute: float) -> None:
        self.participant = participant
        self.session_factory = session_factory
        self.interval_s = 60.0 / labels_per_minute

    def clip_seconds(self, query: ServedQuery) -> float:
        from sqlalchemy import select

        from app.models import Clip

        with self.session_factory() as session:
            rows = session.execute(select(Clip.n_frames, Clip.fps).where(Clip.id.in_(query.clip_ids))).all()
        return max((n / fps for n, fps in rows if fps), default=0.0)

    def __call__(self, query: ServedQuery) -> float:
        shown = time.monotonic()
        for url in query.clip_urls:  # the page loads each clip before it plays
            self.participant.media(url)
        return shown + max(self.clip_seconds(query), self.interval_s) - time.monotonic()


@dataclass
class ConditionLog:
    kind: str
    position: int
    run_id: int | None = None
    started_s: float = math.nan
    """Seconds from the study's start (the benchmark's clock) to the condition's start."""
    seconds: float = math.nan
    labels: int = 0
    skips: int = 0
    refused: int = 0
    """Answers the server refused (409), e.g. one given just as the time ran out."""
    practice_labels: int = 0


@dataclass
class ParticipantLog:
    token: str
    conditions: list[ConditionLog] = field(default_factory=list)
    finished_s: float = math.nan
    error: str | None = None

    @property
    def order(self) -> str:
        return "→".join(c.kind for c in self.conditions)


def questionnaire_answers(name: str, kinds: Sequence[str]) -> dict[str, int | str | None]:
    """A scripted participant's answers: the middle of each scale, a fixed option (or the first
    condition) for each choice, nothing for free text."""
    from app import questionnaire as questionnaires

    answers: dict[str, int | str | None] = {}
    for item in questionnaires.load(name).items:
        if isinstance(item, questionnaires.LikertItem):
            answers[item.id] = (item.scale_min + item.scale_max) // 2
        elif isinstance(item, questionnaires.ChoiceItem):
            answers[item.id] = item.options[0] if item.options else kinds[0]
    return answers


class _UntilOver:
    """The participant, with the server's end of the stage on asking for a query (409 `time_up`
    for a condition, `practice_finished` for practice) taken as the stage's end (`over`), not as
    an error, as the labelling page takes it: the server decides, not our clock or count."""

    def __init__(self, participant: ParticipantClient, code: str) -> None:
        self.participant = participant
        self.code = code
        self.over = False

    def next(self) -> ServedQuery | None:
        try:
            return self.participant.next()
        except ParticipantApiError as exc:
            if exc.code != self.code:
                raise
            self.over = True
            return None

    def __getattr__(self, name: str) -> Any:  # label, stats, retry_after_s: the participant's own
        return getattr(self.participant, name)


def _advance_when_allowed(participant: ParticipantClient, stage: Stage, stop: threading.Event) -> Stage:
    """Leave a timed stage once the server's clock says it is over (it may lag ours a moment)."""
    while True:
        try:
            return participant.advance(stage.index)
        except ParticipantApiError as exc:
            if exc.code not in ("condition_running", "break_not_over") or stop.is_set():
                raise
            time.sleep(0.25)


def walk_study(
    participant: ParticipantClient, log: ParticipantLog, *, session_factory: Any, rater: Any, seed: int,
    t0: float, stop: threading.Event,
) -> None:
    """Go through the study from the start to thanks, as the study page and labelling page do."""
    import numpy as np

    from research.teachers import label_queries

    rng = np.random.default_rng(seed)
    stage = participant.start()
    while stage.kind != "thanks" and not stop.is_set():
        if stage.kind == "consent":
            stage = participant.consent(stage.index)
        elif stage.kind == "samples":
            stage = participant.advance(stage.index)
        elif stage.kind == "practice":
            entry = _condition(log, stage)
            practice = _UntilOver(participant, "practice_finished")
            stats = label_queries(practice, session_factory, rater, rng=rng,  # type: ignore[arg-type]
                                  max_labels=stage.practice_left, done=lambda: stop.is_set() or practice.over,
                                  watch_s=Pace(participant, session_factory, per_minute(entry.kind)))
            entry.practice_labels += stats.answered
            stage = participant.advance(stage.index)
        elif stage.kind == "condition":
            entry = _condition(log, stage)
            entry.started_s = time.monotonic() - t0
            seconds = stage.seconds_left or 0.0
            timed = _UntilOver(participant, "time_up")
            stats = label_queries(
                timed, session_factory, rater, rng=rng, deadline_s=seconds,  # type: ignore[arg-type]
                done=lambda: stop.is_set() or timed.over,
                watch_s=Pace(participant, session_factory, per_minute(entry.kind)),
            )
            entry.seconds, entry.labels, entry.skips, entry.refused = seconds, stats.labels, stats.skips, stats.conflicts
            stage = _advance_when_allowed(participant, stage, stop)
        elif stage.kind == "questionnaire":
            assert stage.questionnaire is not None
            answers = questionnaire_answers(stage.questionnaire, [c.kind for c in log.conditions])
            stage = participant.questionnaire(stage.index, answers)
        elif stage.kind == "break":
            time.sleep(stage.seconds_left or 0.0)
            stage = _advance_when_allowed(participant, stage, stop)
        else:
            raise RuntimeError(f"unknown stage {stage.kind!r}")
    log.finished_s = time.monotonic() - t0


def _condition(log: ParticipantLog, stage: Stage) -> ConditionLog:
    assert stage.position is not None and stage.condition_kind is not None
    while len(log.conditions) <= stage.position:
        log.conditions.append(ConditionLog(kind="", position=len(log.conditions)))
    entry = log.conditions[stage.position]
    entry.kind = stage.condition_kind
    return entry


# ---------------------------------------------------------------------------------------------
# The study


@dataclass(frozen=True)
class Settings:
    env_id: str
    size: Size
    mistake: float
    seed: int
    quick: bool


def set_up(database_url: str, settings: Settings) -> tuple[int, list[str]]:
    """The experiment and its two participants (one per condition order)."""
    from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
    from app.db import make_engine, make_session_factory
    from app.experiments.balancing import add_participants
    from app.migrate import upgrade
    from app.models import Experiment

    upgrade(database_url)
    engine = make_engine(database_url)
    try:
        with make_session_factory(engine)() as session:
            size = settings.size
            experiment = Experiment(
                name="study replay", env_id=settings.env_id, env_kwargs={},
                conditions=dump_conditions([RatingCondition(n_classes=RATING_CLASSES), PreferenceCondition()]),
                flow="study", condition_minutes=size.condition_minutes, break_minutes=size.break_minutes,
                practice_queries=size.practice, total_steps=size.total_steps,
                trainer_config=dict(QUICK_TRAINER) if settings.quick else {},
            )
            session.add(experiment)
            session.flush()
            participants = add_participants(session, experiment=experiment, n=2, rng=random.Random(settings.seed))
            return experiment.id, [p.token for p in participants]
    finally:
        engine.dispose()


def make_rater(env_id: str, mistake: float) -> Any:
    from research.teachers import (
        DEFAULT_RANGES,
        PreferenceNoise,
        PreferenceTeacher,
        RatingNoise,
        RatingTeacher,
        ScriptedRater,
    )

    return ScriptedRater(
        rating=RatingTeacher(DEFAULT_RANGES[env_id], RatingNoise(mistake=mistake)),
        preference=PreferenceTeacher(PreferenceNoise(mistake=mistake)),
    )


@dataclass
class StudyResult:
    settings: Settings
    participants: list[ParticipantLog]
    runs: list[dict[str, Any]]
    """One per participant and condition: its keys and `rows`, one per rollout."""
    study_s: float
    wall_s: float
    started: str
    load_start: tuple[float, float, float]
    load_end: tuple[float, float, float]
    workers: int


def run_study(settings: Settings, work: Path, *, workers: int, log=print) -> StudyResult:  # type: ignore[no-untyped-def]
    from app.db import make_engine, make_session_factory

    database_url = f"sqlite:///{work / 'study.db'}"
    _, tokens = set_up(database_url, settings)
    port = free_port()
    env = {**os.environ, "DATABASE_URL": database_url, "DATA_DIR": str(work / "data"), "HOST": "127.0.0.1",
           "PORT": str(port), "RESEARCHER_PASSWORD": "study-benchmark", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "PYTHONUNBUFFERED": "1"}
    logs = {name: open(work / f"{name}.log", "ab") for name in ["web", *(f"trainer-{i}" for i in range(workers))]}  # noqa: SIM115
    processes: list[subprocess.Popen[bytes]] = []
    engine = make_engine(database_url)
    factory = make_session_factory(engine)
    started = dt.datetime.now(dt.UTC)
    load_start = os.getloadavg()
    t0 = time.monotonic()
    try:
        processes.append(subprocess.Popen([sys.executable, "-m", "app", "serve"], cwd=ROOT, env=env,
                                          stdout=logs["web"], stderr=subprocess.STDOUT))
        wait_for_web_app(port, timeout_s=120)
        for i in range(workers):
            processes.append(subprocess.Popen([sys.executable, "-m", "trainer", "--poll", "0.5"], cwd=ROOT, env=env,
                                              stdout=logs[f"trainer-{i}"], stderr=subprocess.STDOUT))
        rater = make_rater(settings.env_id, settings.mistake)
        stop = threading.Event()
        people = [ParticipantLog(token) for token in tokens]
        clients = [ParticipantClient(f"http://127.0.0.1:{port}/p/{token}", stop=stop) for token in tokens]

        def walk(i: int) -> None:
            try:
                walk_study(clients[i], people[i], session_factory=factory, rater=rater, seed=settings.seed * 100 + i,
                           t0=t0, stop=stop)
            except BaseException as exc:  # noqa: BLE001 - reported below
                people[i].error = f"{type(exc).__name__}: {exc}"
                stop.set()

        threads = [threading.Thread(target=walk, args=(i,), name=f"participant-{i}", daemon=True) for i in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        for client in clients:
            client.close()
        errors = [p.error for p in people if p.error]
        if errors:
            raise RuntimeError(f"a scripted participant stopped: {errors}")
        study_s = time.monotonic() - t0
        log(f"study over after {study_s / 60:.1f} min; training on to {settings.size.total_steps:,} steps")
        _wait_until_trained(factory, processes, log=log)
        runs = collect_runs(factory, people, t0_utc=started)
    finally:
        for process in processes:
            _stop(process)
        for f in logs.values():
            f.close()
        engine.dispose()
    return StudyResult(settings=settings, participants=people, runs=runs, study_s=study_s,
                       wall_s=time.monotonic() - t0, started=started.strftime("%Y-%m-%d %H:%M UTC"),
                       load_start=load_start, load_end=os.getloadavg(), workers=workers)


def _wait_until_trained(factory: Any, processes: Sequence[subprocess.Popen[bytes]], *, log) -> None:  # type: ignore[no-untyped-def]
    from sqlalchemy import select

    from app.models import Run

    last_report = 0.0
    while True:
        with factory() as session:
            runs = session.execute(select(Run.id, Run.status, Run.env_steps, Run.error)).all()
        failed = [r for r in runs if r.status == "failed"]
        if failed:
            raise RuntimeError(f"runs failed: {[(r.id, r.error) for r in failed]}")
        if all(r.status == "done" for r in runs):
            return
        if any(p.poll() is not None for p in processes):
            raise RuntimeError("the web app or a trainer worker exited before the runs were done (see its log)")
        if time.monotonic() - last_report > 60:
            log("  " + ", ".join(f"run {r.id}: {r.status} {r.env_steps:,}" for r in runs))
            last_report = time.monotonic()
        time.sleep(2.0)


def collect_runs(factory: Any, people: Sequence[ParticipantLog], *, t0_utc: dt.datetime) -> list[dict[str, Any]]:
    """Per run, what the worker logged at each rollout's end (true return, labels it trained on)
    and the labels given by then (app.vocabulary.given: the figure every page shows)."""
    import bisect

    from sqlalchemy import select

    from app.models import Assignment, Label, Metric, Participant
    from app.vocabulary import MetricName, given

    runs = []
    with factory() as session:
        for number, person in enumerate(people, start=1):
            participant = session.scalars(select(Participant).where(Participant.token == person.token)).one()
            for assignment in session.scalars(select(Assignment).where(Assignment.participant_id == participant.id)
                                              .order_by(Assignment.position)):
                entry = person.conditions[assignment.position]
                entry.run_id = assignment.run_id
                answered = sorted(t for (t,) in session.execute(
                    select(Label.answered_at).where(Label.run_id == assignment.run_id, *given())))
                metrics = session.execute(
                    select(Metric.step, Metric.name, Metric.value, Metric.created_at)
                    .where(Metric.run_id == assignment.run_id).order_by(Metric.id)
                ).all()
                latest: dict[str, float] = {}
                rows = []
                for step, name, value, created_at in metrics:
                    latest[name] = value
                    if name == MetricName.ROLLOUT_EPISODES:
                        rows.append({
                            "env_steps": int(step),
                            "wall_s": (_aware(created_at) - t0_utc).total_seconds(),
                            "true_return": latest.get(MetricName.ROLLOUT_TRUE_RETURN, math.nan) if value > 0 else math.nan,
                            "episodes": int(value),
                            "labels_used": int(latest.get(MetricName.LABELS_USED, 0)),
                            "labels_given": bisect.bisect_right(answered, created_at),
                        })
                runs.append({
                    "participant": number, "order": person.order, "condition": _name(entry.kind),
                    "position": assignment.position + 1, "labels_given": len(answered), "log": entry, "rows": rows,
                })
    return runs


def _aware(value: dt.datetime) -> dt.datetime:
    return value if value.tzinfo is not None else value.replace(tzinfo=dt.UTC)


def _name(kind: str) -> str:
    return f"rating-{RATING_CLASSES}" if kind == "rating" else kind


# ---------------------------------------------------------------------------------------------
# PPO on the true reward, from the learning benchmark


@dataclass(frozen=True)
class Ceiling:
    final: float
    se: float
    seeds: int
    at_steps: int
    curve: list[tuple[int, float]]
    """Mean true return over seeds at each logged step (for the plot)."""


def true_reward_ceiling(path: Path, env_id: str, total_steps: int, episodes: int) -> Ceiling | None:
    """PPO on the true reward at `total_steps` (or at its runs' end if they are shorter), mean
    ± s.e. over seeds, from learning-runs.csv; None when it has no such rows."""
    if not path.exists():
        return None
    runs = [r for r in read_runs(path) if r["env"] == env_id and r["condition"] == "true-reward"]
    if not runs:
        return None
    finals, ends, by_step = [], [], {}
    for run in runs:
        rows = [row for row in run["rows"] if row["env_steps"] <= total_steps]
        finals.append(final_return(rows, episodes))
        ends.append(rows[-1]["env_steps"] if rows else 0)
        for row in rows:
            if not math.isnan(row["true_return"]):
                by_step.setdefault(row["env_steps"], []).append(row["true_return"])
    mean, se = mean_se(finals)
    curve = sorted((step, sum(v) / len(v)) for step, v in by_step.items())
    return Ceiling(final=mean, se=se, seeds=len(runs), at_steps=min(ends), curve=curve)


# ---------------------------------------------------------------------------------------------
# Output


def write_csv(path: Path, runs: Sequence[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(RUN_FIELDS), lineterminator="\n")
        writer.writeheader()
        for run in runs:
            for row in run["rows"]:
                values = {**{k: run[k] for k in ("participant", "order", "condition", "position")}, **row}
                writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) and not math.isnan(v) else
                                     "" if isinstance(v, float) else v) for k, v in values.items() if k in RUN_FIELDS})


def steps_at(rows: Sequence[dict[str, Any]], wall_s: float) -> int:
    """The env steps of the last rollout logged by `wall_s` (seconds from the study's start)."""
    before = [r for r in rows if r["wall_s"] <= wall_s]
    return int(before[-1]["env_steps"]) if before else 0


def return_at(rows: Sequence[dict[str, Any]], wall_s: float) -> float:
    """The last rollout's true return logged by `wall_s` (seconds from the study's start)."""
    before = [r for r in rows if r["wall_s"] <= wall_s and not math.isnan(r["true_return"])]
    return before[-1]["true_return"] if before else math.nan


def plot(result: StudyResult, ceiling: Ceiling | None, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    colours = {f"rating-{RATING_CLASSES}": "tab:blue", "preference": "tab:orange"}
    for run in result.runs:
        rows = [r for r in run["rows"] if not math.isnan(r["true_return"])]
        style = "-" if run["position"] == 1 else "--"
        label = f"{run['condition']} (participant {run['participant']}, condition {run['position']})"
        colour = colours.get(run["condition"], "tab:grey")
        axes[0].plot([r["wall_s"] / 60 for r in rows], [r["true_return"] for r in rows], style, color=colour, label=label)
        axes[1].plot([r["labels_given"] for r in rows], [r["true_return"] for r in rows], style, color=colour)
        axes[2].plot([r["env_steps"] for r in rows], [r["true_return"] for r in rows], style, color=colour)
    for person in result.participants:
        for entry in person.conditions:
            if not math.isnan(entry.started_s):
                axes[0].axvspan(entry.started_s / 60, (entry.started_s + entry.seconds) / 60,
                                color=colours.get(_name(entry.kind), "grey"), alpha=0.06)
    if ceiling is not None and ceiling.curve:
        axes[2].plot([s for s, _ in ceiling.curve], [v for _, v in ceiling.curve], color="black",
                     label=f"PPO, true reward ({ceiling.seeds} seeds, learning benchmark)")
    axes[0].set(xlabel="wall-clock minutes from the study's start (shaded: conditions)", ylabel="true episode return")
    axes[1].set(xlabel="labels given (not practice, skips or undone)")
    axes[2].set(xlabel="env steps")
    fig.legend(loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(f"Study replay, {result.settings.env_id}: two scripted participants at the paper's pace")
    fig.tight_layout(rect=(0, 0.1, 1, 0.95))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summary_rows(result: StudyResult, ceiling: Ceiling | None) -> list[list[str]]:
    episodes = result.settings.size.final_episodes
    rows = []
    for run in result.runs:
        entry: ConditionLog = run["log"]
        minutes = entry.seconds / 60 if entry.seconds else math.nan
        final = final_return(run["rows"], episodes)
        end_steps = run["rows"][-1]["env_steps"] if run["rows"] else 0
        rows.append([
            run["condition"], f"{run['participant']} ({run['order']}), {run['position']}",
            f"{run['labels_given']}", f"{format_number(run['labels_given'] / minutes, 1)} ({per_minute(entry.kind):g})",
            f"{entry.skips} / {entry.refused}",
            f"{steps_at(run['rows'], entry.started_s):,} – {steps_at(run['rows'], entry.started_s + entry.seconds):,}",
            format_number(return_at(run["rows"], entry.started_s + entry.seconds)),
            format_number(final), f"{end_steps:,}",
            format_pm(ceiling.final, ceiling.se) if ceiling else "–",
            format_number(100 * final / ceiling.final) + "%" if ceiling and ceiling.final > 0 and not math.isnan(final) else "–",
        ])
    return rows


def markdown_section(result: StudyResult, ceiling: Ceiling | None, *, ceiling_path: Path, image: Path,
                     markdown_path: Path, command: str) -> str:
    from benchmarks.common import md_table

    s, size = result.settings, result.settings.size
    machine = machine_info()
    headers = ["condition", "participant (order), position", "labels given", "labels/min (paper)",
               "skips / refused", "env steps during the condition", "true return at the condition's end", "final true return", "env steps",
               "PPO, true reward, at equal steps", "of PPO"]
    if ceiling is None:
        ceiling_line = (f"PPO on the true reward: **no `true-reward` rows for {s.env_id} in "
                        f"`{_rel(ceiling_path, markdown_path)}`**; run `make bench-learning` to add them.")
    else:
        ceiling_line = (f"PPO on the true reward: {ceiling.seeds} seed(s) of the learning benchmark "
                        f"(`{_rel(ceiling_path, markdown_path)}`), final return at "
                        f"{ceiling.at_steps:,} steps" + (" (its runs end there)" if ceiling.at_steps < size.total_steps else "")
                        + "; PPO's own settings there may differ from the study's worker defaults.")
    lines = [
        SECTION_START,
        "",
        f"The paper's study replayed through the product (`benchmarks/study.py`): `python -m app serve` and "
        f"{result.workers} `python -m trainer` workers as processes, one experiment in the study flow with two "
        f"conditions (rating n = {RATING_CLASSES}, preference) on {s.env_id}, and two scripted participants "
        f"(one per condition order) going through consent, samples, practice ({size.practice} queries), "
        f"{size.condition_minutes:g}-minute conditions, questionnaires and a {size.break_minutes:g}-minute break "
        f"over the HTTP API, labelling at the paper's pace ({RATINGS_PER_MINUTE} ratings, {PREFERENCES_PER_MINUTE} "
        f"preferences a minute; each clip watched for its length) with BPref noise (mistake {s.mistake:g}). "
        f"Then every run trains on to {size.total_steps:,} env steps. A run whose participant has started but is not yet in "
        "its practice or condition holds once its clip queue is full (docs/crowd-studies.md), so a second condition's run "
        "does not train far on an untrained reward model before its labels come: the steps each run had reached during "
        "its condition are in the table.",
        "",
        "```",
        command,
        "```",
        "",
        f"- {result.started}; the study took {result.study_s / 60:.1f} min, everything {result.wall_s / 60:.1f} min",
        f"- Machine: {machine['cpu']}, {machine['cores']} cores, GPU {machine['gpu']}; load average at start "
        f"{', '.join(f'{v:.2f}' for v in result.load_start)}, at end {', '.join(f'{v:.2f}' for v in result.load_end)}",
        f"- {ceiling_line}",
        f"- Final true return: the episode-weighted mean over the last rollouts with episodes, as few as "
        f"hold {size.final_episodes} episode(s), the learning benchmark's rule; labels given count as every page counts them "
        "(docs/study-protocol.md).",
        "",
        md_table(headers, summary_rows(result, ceiling), align="llrrrrrrrrr"),
        "",
        f"![study replay]({_rel(image, markdown_path)})",
        "",
        SECTION_END,
    ]
    return "\n".join(lines)


def _rel(path: Path, markdown_path: Path) -> str:
    try:
        return os.path.relpath(path.resolve(), markdown_path.resolve().parent)
    except ValueError:
        return str(path)


def print_summary(result: StudyResult, ceiling: Ceiling | None, log=print) -> None:  # type: ignore[no-untyped-def]
    log(f"study replay, {result.settings.env_id}: study {result.study_s / 60:.1f} min, all {result.wall_s / 60:.1f} min")
    for row in summary_rows(result, ceiling):
        log("  " + " | ".join(row))
    if ceiling is None:
        log("  PPO on the true reward: no true-reward rows in the learning benchmark's CSV")


# ---------------------------------------------------------------------------------------------
# Command line


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.study", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--condition-minutes", type=float)
    parser.add_argument("--break-minutes", type=float)
    parser.add_argument("--practice", type=int, help="practice queries before each condition")
    parser.add_argument("--total-steps", type=int, help="env steps each run trains to")
    parser.add_argument("--mistake", type=float, default=0.1, help="BPref mistake rate of the scripted participants")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=4,
                        help="trainer worker processes (default one per run: with fewer, a worker takes the "
                        "lowest-numbered run with people, so one participant's later run can hold a worker "
                        "while the other participant waits for clips)")
    parser.add_argument("--out", type=Path, help="CSV and plot folder (default docs/, or data/study-quick/ with --quick)")
    parser.add_argument("--markdown", type=Path, help="the benchmarks page to write the section into "
                        "(default docs/benchmarks.md; none with --quick unless given)")
    parser.add_argument("--learning-csv", type=Path, help="PPO on the true reward from here (default <out>/learning-runs.csv)")
    parser.add_argument("--work", type=Path, help="keep the database and logs here (default: a temporary folder)")
    parser.add_argument("--quick", action="store_true", help="20-second conditions and a few thousand steps")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    from research.teachers import DEFAULT_RANGES

    if args.env not in DEFAULT_RANGES:
        raise SystemExit(f"--env: no measured rating range for {args.env!r} (docs/teachers.md): {sorted(DEFAULT_RANGES)}")
    base = QUICK_SIZE if args.quick else DEFAULT_SIZE
    size = Size(
        condition_minutes=base.condition_minutes if args.condition_minutes is None else args.condition_minutes,
        break_minutes=base.break_minutes if args.break_minutes is None else args.break_minutes,
        practice=base.practice if args.practice is None else args.practice,
        total_steps=base.total_steps if args.total_steps is None else args.total_steps,
        final_episodes=base.final_episodes,
    )
    if size.condition_minutes <= 0 or size.break_minutes < 0 or size.practice < 0 or size.total_steps <= 0:
        raise SystemExit("--condition-minutes and --total-steps must be positive, --break-minutes and --practice not negative")
    if not 0 <= args.mistake <= 1 or args.workers < 1:
        raise SystemExit("--mistake must be within [0, 1] and --workers at least 1")
    out = args.out or (ROOT / "data" / "study-quick" if args.quick else ROOT / "docs")
    markdown = args.markdown or (None if args.quick else ROOT / "docs" / "benchmarks.md")
    learning_csv = args.learning_csv or out / "learning-runs.csv"
    settings = Settings(env_id=args.env, size=size, mistake=args.mistake, seed=args.seed, quick=args.quick)

    with tempfile.TemporaryDirectory(prefix="rbrl-study-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        result = run_study(settings, work, workers=args.workers)
    ceiling = true_reward_ceiling(learning_csv, args.env, size.total_steps, size.final_episodes)
    write_csv(out / "study-runs.csv", result.runs)
    image = plot(result, ceiling, out / f"study-{args.env}.png")
    print_summary(result, ceiling)
    if markdown is not None:
        section = markdown_section(result, ceiling, ceiling_path=learning_csv, image=image, markdown_path=markdown,
                                   command=command_line("benchmarks.study", list(argv if argv is not None else sys.argv[1:])))
        update_marked_section(markdown, HEADING, SECTION_START, SECTION_END, section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
