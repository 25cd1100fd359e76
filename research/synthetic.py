"""Synthetic feedback experiments through the worker's own loop.

A learned-reward run here is a real run of the product: an experiment and a run in a SQLite
database of the run's own folder, trained by the worker (`trainer.worker.work`: its feedback
loop picks queries, its clip process renders and queues them, it retrains the reward ensemble
and checkpoints), while a synthetic teacher (research.teachers) answers the queries as a
participant, either in process through the web app's own service functions or through the
HTTP API of a web app served for the run (`via="http"`). The label schedule only caps how
many answers the teacher has given by each env step; which queries, and when the reward model
retrains, is the worker's business, as with people.

A "true-reward" run is PPO on the env's own reward with the same PPO settings, trained by the
same worker (a run whose `reward_source` is "env": nothing is asked or trained but the policy):
the ceiling the learned-reward runs are measured against.

Every run is resumable: its folder holds the database and checkpoints; running the same config
on the same folder again goes on from there. (A true-reward folder of the driver before, its
policy, statistics and rows.json, is brought into a database first, `_bring_in_old_folder`.)

    result = run_synthetic(SyntheticConfig("HalfCheetah-v5", feedback="rating", n_classes=4), Path("runs/a"))
"""

from __future__ import annotations

import bisect
import json
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import trainer  # noqa: F401  (sets MUJOCO_GL before anything loads mujoco)
from app.vocabulary import PREFERENCE, RATING, MetricName, condition_name
from research.teachers import (
    DEFAULT_RANGES,
    PreferenceNoise,
    PreferenceTeacher,
    RatingNoise,
    RatingRange,
    RatingTeacher,
    ScriptedRater,
    TeacherStats,
    label_queries,
)

TRUE_REWARD = "true-reward"
FEEDBACK_KINDS = (RATING, PREFERENCE, TRUE_REWARD)
VIAS = ("store", "http")


log = logging.getLogger(__name__)

@dataclass(frozen=True)
class SyntheticConfig:
    """One synthetic experiment run: env, feedback kind, label budget and schedule, learner."""

    env_id: str
    feedback: str = RATING
    """"rating" (RbRL), "preference" (PbRL) or "true-reward" (PPO on the env's reward: the ceiling)."""
    n_classes: int | None = None
    """Rating classes n; required for "rating", ignored otherwise."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    segment_steps: int = 50
    """Steps per queried segment (the paper's 50)."""
    total_steps: int = 100_000
    label_budget: int = 400
    """Answers the teacher gives over the run (skips count); a preference (one pair) is one."""
    labels_per_round: int = 50
    """Answers allowed at each round of the schedule."""
    first_feedback_steps: int = 2048
    """The first round opens at this many env steps."""
    feedback_every: int = 10_000
    """Later rounds open every this many env steps."""
    query_selection: str = "disagreement"
    seed: int = 0
    ppo: Mapping[str, Any] = field(default_factory=dict)
    """A `preset` and PPOConfig overrides (run_settings.sections.ppo_config); the env's preset by default."""
    reward: Mapping[str, Any] = field(default_factory=dict)
    """RewardModelConfig overrides; the worker's defaults otherwise."""
    run: Mapping[str, Any] = field(default_factory=dict)
    """RunConfig overrides (e.g. queue_size, pool_size, checkpoint_every)."""
    render: Mapping[str, Any] = field(default_factory=dict)
    """RenderConfig overrides for the queries' clips; the worker's defaults otherwise. A teacher
    reads true returns, not pixels, so small clips change no label, only the clip process's time."""
    rating_range: RatingRange | None = None
    """The rating teacher's per-step range; None takes research.teachers.DEFAULT_RANGES[env_id]."""
    rating_noise: RatingNoise = field(default_factory=RatingNoise)
    preference_noise: PreferenceNoise = field(default_factory=PreferenceNoise)
    via: str = "store"
    """How the teacher reaches the run: "store" (the web app's services, in process) or "http"."""

    def __post_init__(self) -> None:
        if self.feedback not in FEEDBACK_KINDS:
            raise ValueError(f"feedback must be one of {FEEDBACK_KINDS}, got {self.feedback!r}")
        if self.feedback == RATING and (self.n_classes is None or self.n_classes < 2):
            raise ValueError(f"rating feedback needs n_classes >= 2, got {self.n_classes}")
        if self.via not in VIAS:
            raise ValueError(f"via must be one of {VIAS}, got {self.via!r}")
        if self.label_budget < 0 or self.labels_per_round < 1:
            raise ValueError("need label_budget >= 0 and labels_per_round >= 1")
        if self.segment_steps < 1 or self.total_steps < 1 or self.feedback_every < 1:
            raise ValueError("segment_steps, total_steps and feedback_every must be positive")

    @property
    def condition(self) -> str:
        """The condition's name, as the product names it: "rating-4", "preference", or "true-reward"."""
        if self.feedback == TRUE_REWARD:
            return TRUE_REWARD
        return condition_name(self.feedback, self.n_classes)

    def labels_allowed(self, env_steps: int) -> int:
        """Answers the schedule allows by `env_steps`: a round's worth at the first round and at
        every `feedback_every` steps after it, up to the budget."""
        if env_steps < self.first_feedback_steps:
            return 0
        rounds = 1 + (env_steps - self.first_feedback_steps) // self.feedback_every
        return min(self.label_budget, rounds * self.labels_per_round)

    def teacher_range(self) -> RatingRange:
        if self.rating_range is not None:
            return self.rating_range
        try:
            return DEFAULT_RANGES[self.env_id]
        except KeyError:
            raise ValueError(f"no default rating range for {self.env_id}: pass rating_range") from None

    def rater(self) -> ScriptedRater:
        if self.feedback == RATING:
            return ScriptedRater(rating=RatingTeacher(self.teacher_range(), self.rating_noise), n_classes=self.n_classes)
        return ScriptedRater(preference=PreferenceTeacher(self.preference_noise))


@dataclass(frozen=True)
class RolloutRow:
    """Progress at the end of one PPO rollout."""

    env_steps: int
    true_return: float
    """Mean ground-truth return of the episodes that ended during this rollout; NaN if none did."""
    episodes: int
    true_return_last100: float
    """SB3's own smoothing: mean over the last ≤ 100 episodes."""
    labels_used: int
    """Labels the newest reward model had trained on."""
    queries_asked: int
    """Answers the teacher had given (skips count)."""
    reward_accuracy: float
    """Training-label accuracy of the newest reward model; NaN before the first."""
    reward_spearman: float
    """Spearman of predicted vs true returns over unlabelled candidates, after the newest
    retraining (held out: none of them was a label); NaN before."""
    wall_s: float
    """Seconds since the run started (time the run was stopped between resumes not counted
    for true-reward runs; counted for learned-reward runs, whose times come from the database)."""


@dataclass(frozen=True)
class FeedbackRound:
    """One retraining of the reward model, as the worker logged it."""

    env_steps: int
    labels_total: int
    reward_loss: float
    reward_accuracy: float
    reward_spearman: float
    class_counts: tuple[int, ...]
    """Ratings: trainable labels so far per class. Preferences: (a, b, equal)."""
    train_s: float


@dataclass
class SyntheticResult:
    config: SyntheticConfig
    rows: list[RolloutRow]
    rounds: list[FeedbackRound]
    wall_s: float
    teacher: TeacherStats | None = None

    @property
    def labels_used(self) -> int:
        return self.rows[-1].labels_used if self.rows else 0

    @property
    def queries_asked(self) -> int:
        return self.rows[-1].queries_asked if self.rows else 0


def run_synthetic(config: SyntheticConfig, workdir: Path, *, stop: threading.Event | None = None) -> SyntheticResult:
    """Train one run to `config.total_steps` (or until `stop`), resuming from `workdir` if it holds one."""
    workdir.mkdir(parents=True, exist_ok=True)
    return _run_in_worker(config, workdir, stop or threading.Event())


def read_run(config: SyntheticConfig, workdir: Path) -> SyntheticResult | None:
    """What `workdir` holds of a run, without training: its rows and rounds so far (of a run
    stopped part-way, or still going in another process), or None where nothing is there. A
    true-reward folder of the driver before holds the rows of its last checkpoint; a run's
    database, all it logged."""
    if not (workdir / "run.db").exists():
        if config.feedback == TRUE_REWARD and (workdir / OLD_ROWS).exists():
            rows = _old_rows(workdir)
            return SyntheticResult(config=config, rows=rows, rounds=[], wall_s=rows[-1].wall_s if rows else 0.0)
        return None
    from sqlalchemy import select

    from app.db import make_engine, make_session_factory
    from app.models import Run

    engine = make_engine(f"sqlite:///{workdir / 'run.db'}")
    try:
        factory = make_session_factory(engine)
        with factory() as session:
            run_id = session.scalar(select(Run.id).limit(1))
        if run_id is None:
            return None
        rows, rounds = _history(factory, run_id, config)
    finally:
        engine.dispose()
    return SyntheticResult(config=config, rows=rows, rounds=rounds, wall_s=rows[-1].wall_s if rows else 0.0)


# ---------------------------------------------------------------------------------------------
# Every run through the worker's loop; a learned reward taught by a teacher


@dataclass(frozen=True)
class _Study:
    run_id: int
    token: str | None
    """The teacher's participant token; None for a true-reward run, which nobody labels."""


def _set_up(session: Any, config: SyntheticConfig) -> _Study:
    """The run's experiment, run and participant: made on first use, found on a resume."""
    from sqlalchemy import select

    from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
    from app.experiments.records import assign, create_participant, create_run
    from app.models import Experiment, Participant, Run, utcnow
    from run_settings.run import ENV_REWARD

    experiment = session.scalar(select(Experiment).limit(1))
    if experiment is None:
        # A true-reward run asks nothing: its condition (preference) only fills the column.
        condition = (
            RatingCondition(n_classes=config.n_classes)
            if config.feedback == RATING
            else PreferenceCondition()
        )
        experiment = Experiment(
            name=f"synthetic {config.env_id} {config.condition} seed {config.seed}",
            env_id=config.env_id,
            env_kwargs=dict(config.env_kwargs),
            flow="open",
            conditions=dump_conditions([condition]),
            segment_seconds=None,
            segment_steps=config.segment_steps,
            total_steps=config.total_steps,
            # One retraining per round of the schedule, as in the authors' experiments.
            retrain_every=config.labels_per_round,
            query_selection=config.query_selection,
            trainer_config={
                "ppo": dict(config.ppo),
                "reward": dict(config.reward),
                "render": dict(config.render),
                # Retraining by env steps, not by the clock: on any machine the same.
                "retrain_blocking": True,
                "retrain_idle_s": 1e9,
                **({"reward_source": ENV_REWARD} if config.feedback == TRUE_REWARD else {}),
                **dict(config.run),
            },
        )
        session.add(experiment)
        session.flush()
        run = create_run(session, experiment=experiment, condition=condition, seed=config.seed)
        if config.feedback == TRUE_REWARD:
            return _Study(run.id, None)
        participant = create_participant(session, experiment=experiment)
        assign(session, participant=participant, run=run, position=0, started_at=utcnow())
        return _Study(run.id, participant.token)
    run = session.scalar(select(Run).where(Run.experiment_id == experiment.id))
    participant = session.scalar(select(Participant).where(Participant.experiment_id == experiment.id))
    return _Study(run.id, participant.token if participant is not None else None)


def _run_in_worker(config: SyntheticConfig, workdir: Path, stop: threading.Event) -> SyntheticResult:
    from sqlalchemy import update

    from app.db import make_engine, make_session_factory, session_scope
    from app.migrate import upgrade
    from app.models import Run, RunStatus
    from trainer.rl.envs import route_mujoco_warnings
    from trainer.worker import work

    route_mujoco_warnings()
    database_url = f"sqlite:///{workdir / 'run.db'}"
    _start_afresh_unless_resumable(workdir)
    brought_in = config.feedback == TRUE_REWARD and (workdir / OLD_POLICY).exists() and not (workdir / "run.db").exists()
    upgrade(database_url)
    engine = make_engine(database_url)
    factory = make_session_factory(engine)
    with session_scope(factory) as session:
        study = _set_up(session, config)
        # Only this process trains this database's run: one left running was stopped mid-way.
        session.execute(
            update(Run)
            .where(Run.id == study.run_id, Run.status == RunStatus.running.value)
            .values(status=RunStatus.queued.value, worker_id=None, lease_expires_at=None)
        )
        _lengthen(session, study.run_id, config.total_steps)
    if brought_in:
        _bring_in_old_folder(factory, study.run_id, workdir)
    started = time.perf_counter()
    teacher_stats: TeacherStats | None = None
    if _run_status(factory, study.run_id) != RunStatus.done.value:
        if study.token is None:  # the env's reward: nobody to teach
            work(session_factory=factory, data_dir=workdir, stop=stop, max_runs=1, poll_s=0.2)
        else:
            teacher_stats = _teach(config, workdir, factory, study.run_id, study.token, stop, database_url)
    rows, rounds = _history(factory, study.run_id, config)
    engine.dispose()
    return SyntheticResult(
        config=config, rows=rows, rounds=rounds, wall_s=rows[-1].wall_s if rows else time.perf_counter() - started,
        teacher=teacher_stats,
    )


def _lengthen(session: Any, run_id: int, total_steps: int) -> None:
    """The same run asked for more steps goes on from where it ended (its newest checkpoint)."""
    from app.models import Run, RunStatus

    run = session.get(Run, run_id)
    if run.total_steps >= total_steps:
        return
    run.total_steps = run.experiment.total_steps = total_steps
    if run.status == RunStatus.done.value:
        run.status, run.finished_at, run.worker_id = RunStatus.queued.value, None, None


def _teach(
    config: SyntheticConfig, workdir: Path, factory: Any, run_id: int, token: str, stop: threading.Event,
    database_url: str,
) -> TeacherStats | None:
    """Train the run with the worker while the teacher answers its queries as its participant."""
    from research.participant_client import InProcessParticipant, ParticipantClient
    from trainer.worker import work

    server = _WebApp(database_url) if config.via == "http" else None
    participant = (
        ParticipantClient(f"{server.url}/p/{token}")
        if server is not None
        else InProcessParticipant(factory, token)
    )
    if isinstance(participant, ParticipantClient):
        participant.start()
    finished = threading.Event()
    answered_before = _answers_given(factory, run_id)
    teacher_rng = np.random.default_rng([config.seed, answered_before])
    # Answers the teacher may have given by now: moved only by the gate, at a rollout end
    # once every query asked is queued, so it answers the same queries on any machine.
    opened = answered_before

    def allowance() -> int:
        return opened - answered_before

    outcome: dict[str, TeacherStats] = {}

    def teach() -> None:
        outcome["stats"] = label_queries(
            participant, factory, config.rater(), rng=teacher_rng, allowance=allowance,
            done=lambda: finished.is_set() or stop.is_set(),
        )

    def gate(loop: Any, steps: int) -> None:
        """Hold the learner at a rollout end until the teacher has given what is due by now,
        or has nothing left to answer: labels come at the same env steps on any machine.
        The teacher starts only once the clip process has queued every query asked: which
        clips were ready when it looked would otherwise decide what it answered."""
        nonlocal opened
        due = config.labels_allowed(steps)
        if _answers_given(factory, run_id) >= due:
            return
        while not stop.is_set() and loop.clips.in_flight > 0:
            if not loop.clips.alive:
                raise RuntimeError("the clip process has stopped: no queries can come")
            time.sleep(0.02)
        opened = due
        while not stop.is_set() and teacher.is_alive() and (given := _answers_given(factory, run_id)) < due:
            if not loop.clips.alive:
                raise RuntimeError("the clip process has stopped: no queries can come")
            # A round larger than the queue asks the rest at once; an empty pool ends it.
            if loop.clips.in_flight == 0 and _open_queries(factory, run_id) == 0 and loop.ask(due - given) == 0:
                return
            time.sleep(0.02)

    teacher = threading.Thread(target=teach, name="synthetic-teacher", daemon=True)
    teacher.start()
    try:
        work(session_factory=factory, data_dir=workdir, stop=stop, max_runs=1, poll_s=0.2, rollout_gate=gate)
    finally:
        finished.set()
        teacher.join()
        if isinstance(participant, ParticipantClient):
            participant.close()
        if server is not None:
            server.close()
    return outcome.get("stats")


def _start_afresh_unless_resumable(workdir: Path) -> None:
    """Remove a run's database if the run can only start over: not done and no checkpoint (its
    process was killed before the first one). PPO would begin again at step 0 while the labels
    given to the lost policy's segments stayed, more than the schedule allows that early, so
    the run would not be the benchmark's. (A worker that was stopped saves a checkpoint first.)"""
    import sqlite3

    db = workdir / "run.db"
    if not db.exists():
        return
    with sqlite3.connect(db) as con:
        try:
            done = con.execute("SELECT count(*) FROM run WHERE status = 'done'").fetchone()[0]
            saved = con.execute("SELECT count(*) FROM checkpoint").fetchone()[0]
        except sqlite3.OperationalError:  # no tables yet: nothing was stored
            done = saved = 0
    con.close()  # the with block commits; it does not close
    if done or saved:
        return
    log.warning("%s: the run stopped before its first checkpoint; starting it afresh", workdir)
    for path in workdir.glob("run.db*"):
        path.unlink()


# What a true-reward run of the driver before left in its folder: PPO (policy, optimizer, steps),
# VecNormalize's statistics where it normalised, and its rows up to that checkpoint.
OLD_POLICY, OLD_STATISTICS, OLD_ROWS = "ppo.zip", "vecnormalize.pkl", "rows.json"


def _old_rows(workdir: Path) -> list[RolloutRow]:
    """rows.json's rows up to the step its policy was saved at (the rows are written after it)."""
    from stable_baselines3.common.save_util import load_from_zip_file

    saved, _, _ = load_from_zip_file(workdir / OLD_POLICY, load_data=True, device="cpu")
    rows = [RolloutRow(**r) for r in json.loads((workdir / OLD_ROWS).read_text())]
    return [r for r in rows if r.env_steps <= int(saved["num_timesteps"])]


def _bring_in_old_folder(factory: Any, run_id: int, workdir: Path) -> None:
    """Make a true-reward folder of the driver before this database's run, so the worker goes on
    where it stopped: its rows become the run's metrics (the same rows come back, wall times
    included) and its policy and statistics the run's checkpoint v1, which resumes as the driver
    before resumed it. The old files go once the database holds them."""
    from datetime import timedelta

    import torch
    from stable_baselines3 import PPO

    from app.db import session_scope
    from app.models import Metric, utcnow
    from trainer import checkpoints, store

    rows = _old_rows(workdir)
    steps = rows[-1].env_steps if rows else 0
    worker_id = "synthetic:old-folder"
    with session_scope(factory) as session:
        run = store.claim_run(session, worker_id=worker_id, lease_s=600)
        assert run is not None and run.id == run_id
        seed = run.seed
        # The rows' wall times count from the run's start: it started that long before now.
        start = utcnow() - timedelta(seconds=rows[-1].wall_s if rows else 0.0)
        metrics = [Metric(run_id=run_id, step=0, name=MetricName.ENV_STEPS, value=0.0, created_at=start)]
        for row in rows:
            at = start + timedelta(seconds=row.wall_s)
            values = {MetricName.ENV_STEPS: float(row.env_steps)}
            if math.isfinite(row.true_return_last100):
                values[MetricName.TRUE_EPISODE_RETURN] = row.true_return_last100
            if row.episodes:
                values[MetricName.ROLLOUT_TRUE_RETURN] = row.true_return
            values[MetricName.ROLLOUT_EPISODES] = float(row.episodes)  # last, as the worker logs them
            metrics += [Metric(run_id=run_id, step=row.env_steps, name=k, value=v, created_at=at) for k, v in values.items()]
        session.add_all(metrics)
        session.flush()
        folder = checkpoints.version_dir(workdir / "checkpoints" / f"run-{run_id}", 1)
        folder.mkdir(parents=True, exist_ok=True)
        for name in (OLD_POLICY, OLD_STATISTICS):
            if (workdir / name).exists():
                (folder / name).write_bytes((workdir / name).read_bytes())
        (folder / "rng.json").write_text(json.dumps(np.random.default_rng(seed).bit_generator.state))
        # Torch as the driver before went on: as PPO's load leaves it (reseeded, then the policy built).
        PPO.load(workdir / OLD_POLICY, device="cpu")
        torch.save(torch.get_rng_state(), folder / "torch_rng.pt")
        checkpoints.save(
            session, options=checkpoints.CheckpointOptions(), run_id=run_id, worker_id=worker_id, version=1,
            directory=folder, env_steps=steps, label_ids=[],
        )
        store.release_run(session, run_id=run_id, worker_id=worker_id, env_steps=steps)
    log.info("%s: the true-reward run's folder of the driver before is the run's checkpoint now, at %d steps",
             workdir, steps)  # fmt: skip
    for name in (OLD_POLICY, OLD_STATISTICS, OLD_ROWS):
        (workdir / name).unlink(missing_ok=True)


def policy_folder(workdir: Path) -> Path:
    """The folder holding a run's newest policy (ppo.zip, and vecnormalize.pkl where it
    normalised): its newest checkpoint, unpacked from its database; a true-reward folder of the
    driver before is its own."""
    from sqlalchemy import select

    from app.db import make_engine, make_session_factory
    from app.models import Run
    from trainer import checkpoints, store

    if not (workdir / "run.db").exists():
        return workdir
    engine = make_engine(f"sqlite:///{workdir / 'run.db'}")
    try:
        with make_session_factory(engine)() as session:
            run_id = session.scalar(select(Run.id).limit(1))
            checkpoint = store.latest_checkpoint(session, run_id=run_id) if run_id is not None else None
            if checkpoint is None:
                raise FileNotFoundError(f"{workdir}: the run has no checkpoint yet")
            return checkpoints.unpack(
                session, checkpoint, checkpoint_dir=workdir / "checkpoints" / f"run-{run_id}", needed=(OLD_POLICY,)
            )
    finally:
        engine.dispose()


def _run_status(factory: Any, run_id: int) -> str:
    from app.models import Run

    with factory() as session:
        return str(session.get(Run, run_id).status)


def _answers_given(factory: Any, run_id: int) -> int:
    from sqlalchemy import func, select

    from app.models import Label
    from app.vocabulary import answered

    with factory() as session:
        return int(session.scalar(select(func.count(Label.id)).where(Label.run_id == run_id, *answered())) or 0)


def _open_queries(factory: Any, run_id: int) -> int:
    """Queries waiting for an answer: queued, or on the teacher's screen."""
    from sqlalchemy import func, select

    from app.models import Query, QueryStatus

    with factory() as session:
        return int(
            session.scalar(
                select(func.count(Query.id)).where(
                    Query.run_id == run_id, Query.status.in_([QueryStatus.pending.value, QueryStatus.served.value])
                )
            )
            or 0
        )


def _history(factory: Any, run_id: int, config: SyntheticConfig) -> tuple[list[RolloutRow], list[FeedbackRound]]:
    """Per-rollout rows and per-retraining rounds, from what the worker logged and the labels given."""
    from sqlalchemy import select

    from app.models import Label, Metric
    from app.vocabulary import answered, trainable

    with factory() as session:
        metrics = session.execute(
            select(Metric.step, Metric.name, Metric.value, Metric.created_at).where(Metric.run_id == run_id)
            .order_by(Metric.id)
        ).all()
        answers = sorted(
            t for (t,) in session.execute(select(Label.answered_at).where(Label.run_id == run_id, *answered()))
        )
        kept = session.execute(
            select(Label.answered_at, Label.rating, Label.preference).where(Label.run_id == run_id, *trainable())
        ).all()
    if not metrics:
        return [], []
    t0 = metrics[0].created_at
    # Everything logged at one rollout end carries its step: the rollout's own figures first,
    # then (after the teacher's answers) any retraining. A row shows the state at the end of
    # it all, so answers are counted up to the next rollout end's first metric.
    by_step: dict[int, list[Any]] = {}
    for metric in metrics:
        by_step.setdefault(metric.step, []).append(metric)
    steps = sorted(by_step)
    latest: dict[str, float] = {}
    rows: list[RolloutRow] = []
    rounds: list[FeedbackRound] = []
    for i, step in enumerate(steps):
        logged = {m.name: m for m in by_step[step]}
        latest.update({m.name: m.value for m in by_step[step]})
        if MetricName.REWARD_LOSS in logged:
            trained_at = logged[MetricName.REWARD_LOSS].created_at
            rounds.append(
                FeedbackRound(
                    env_steps=step,
                    labels_total=int(latest.get(MetricName.LABELS_USED, 0)),
                    reward_loss=logged[MetricName.REWARD_LOSS].value,
                    reward_accuracy=latest.get(MetricName.REWARD_ACCURACY, math.nan),
                    reward_spearman=logged[MetricName.REWARD_SPEARMAN].value
                    if MetricName.REWARD_SPEARMAN in logged
                    else math.nan,
                    class_counts=_class_counts(config, [k for k in kept if k[0] <= trained_at]),
                    train_s=latest.get(MetricName.REWARD_TRAIN_SECONDS, math.nan),
                )
            )
        if MetricName.ROLLOUT_EPISODES in logged:
            episodes = int(logged[MetricName.ROLLOUT_EPISODES].value)
            cutoff = by_step[steps[i + 1]][0].created_at if i + 1 < len(steps) else None
            rows.append(
                RolloutRow(
                    env_steps=step,
                    true_return=logged[MetricName.ROLLOUT_TRUE_RETURN].value if episodes else math.nan,
                    episodes=episodes,
                    true_return_last100=latest.get(MetricName.TRUE_EPISODE_RETURN, math.nan),
                    labels_used=int(latest.get(MetricName.LABELS_USED, 0)),
                    queries_asked=len(answers) if cutoff is None else bisect.bisect_right(answers, cutoff),
                    reward_accuracy=latest.get(MetricName.REWARD_ACCURACY, math.nan),
                    reward_spearman=latest.get(MetricName.REWARD_SPEARMAN, math.nan),
                    wall_s=(logged[MetricName.ROLLOUT_EPISODES].created_at - t0).total_seconds(),
                )
            )
    return rows, rounds


def _class_counts(config: SyntheticConfig, labels: list[Any]) -> tuple[int, ...]:
    if config.feedback == RATING:
        assert config.n_classes is not None
        counts = np.bincount([int(r) for _, r, _ in labels], minlength=config.n_classes)
        return tuple(int(c) for c in counts)
    prefs = np.array([p for _, _, p in labels], dtype=float)
    return (int((prefs == 0).sum()), int((prefs == 1).sum()), int((prefs == 0.5).sum()))


class _WebApp:
    """The web app served on a free local port, in a thread of this process, for `via="http"`."""

    def __init__(self, database_url: str) -> None:
        import socket

        import uvicorn

        from app.main import create_app
        from app.settings import Settings

        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        app = create_app(Settings(database_url=database_url, researcher_password="synthetic-benchmark"))
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, name="synthetic-web", daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("the web app did not start")
            time.sleep(0.05)

    def close(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
