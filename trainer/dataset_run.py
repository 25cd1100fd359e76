"""A run whose clips come from an existing Minari dataset (`Experiment.source_dataset`): no policy
is trained. The worker claims it as any run (trainer.worker.work) and then, until the dataset's
segments are all asked about:

  1. tops the run's queue up: candidates drawn at random from the segments not yet asked about,
     picked by the run's query selection (trainer.rl.queries) once the reward ensemble has
     labels to go by, and at random until then; the clip process (trainer.clip_writer) renders
     them as a live run's, and writes the same segment, clip and query rows;
  2. retrains the reward ensemble as labels come (trainer.retraining), in the background as a
     live run does, so that the next picks follow it, and logs the reward model's metrics;
  3. renews its lease; a pause or stop asked, nobody wanting the run, or a run needed sooner
     (trainer.store.should_yield) lets it go, queued again, and whoever takes it next goes on
     with the segments not yet asked about (a segment's `env_step` says where in the dataset it
     lies), its reward ensemble retrained on the labels so far.

Then the run is done; its queued clips are still served. The dataset's episodes are cut into
segments of the experiment's length (app.experiments.dataset_source), each with the states to
render it: from the episodes' infos, or replayed from each episode's recorded start; an episode
whose replay leaves its stored observations is left out, and the log says so.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from app.db import session_scope
from app.environments import make_env, segment_steps_for
from app.experiments.dataset_source import (
    DatasetRefused,
    SegmentRef,
    check_source,
    episode_metadata,
    episode_states,
    episodes,
    open_dataset,
    segment_refs,
)
from app.models import Experiment, Run, RunStatus
from app.vocabulary import DEFAULT_SEGMENT_SECONDS
from run_settings.run import RunConfig, run_config_from_experiment
from trainer import retraining, store
from trainer.clip_writer import ClipJob, ClipWriter
from trainer.rl.envs import env_dt
from trainer.rl.queries import pick_pairs, pick_ratings
from trainer.rl.reward_model import RewardEnsemble
from trainer.rl.segments import SegmentData

log = logging.getLogger(__name__)

POLL_S = 2.0
"""How often a dataset run looks for new labels and tops its queue up."""
HELD_OUT = 500
"""Segments drawn and not asked about, newest first, that the reward model's held-out Spearman
is measured on after each round (a live run's: its pool's newest 500)."""
_EPISODES_KEPT = 16
"""Episodes whose states are kept in memory, so that candidates of one episode replay it once."""


class DatasetSegments:
    """The dataset's segments not yet asked about, each made into a SegmentData when drawn."""

    def __init__(self, choice: str, config: RunConfig, *, taken: set[int]) -> None:
        self.source = check_source(
            choice, env_id=config.env_id, env_kwargs=config.env_kwargs, segment_steps=config.segment_steps
        )
        _, self.dataset = open_dataset(choice)
        self.metadata = episode_metadata(self.dataset)
        every = segment_refs([int(m["total_steps"]) for m in self.metadata], config.segment_steps)
        self.total = len(every)
        self.refs: list[SegmentRef] = [r for r in every if r.env_step not in taken]
        self.env = make_env(config.env_id, config.env_kwargs)
        self._episodes: OrderedDict[int, tuple[Any, np.ndarray, np.ndarray]] = OrderedDict()
        # Drawn and not asked about, by env_step, oldest first: the held-out check's segments.
        self.passed: OrderedDict[int, SegmentData] = OrderedDict()

    def __len__(self) -> int:
        return len(self.refs)

    @property
    def dims(self) -> tuple[int, int]:
        obs, act = self.dataset.observation_space.shape, self.dataset.action_space.shape
        return int(np.prod(obs)), int(np.prod(act))

    @property
    def asked(self) -> int:
        """Segments of the dataset asked about, by this worker or before."""
        return self.total - len(self.refs)

    def _episode(self, index: int) -> tuple[Any, np.ndarray, np.ndarray] | None:
        if index in self._episodes:
            self._episodes.move_to_end(index)
            return self._episodes[index]
        episode = next(iter(episodes(self.dataset, [index])))
        try:
            qpos, qvel = episode_states(self.env, episode, self.metadata[index], self.source.states)
        except DatasetRefused as exc:
            log.warning("dataset %s: episode %d left out: %s", self.source.choice, index, exc)
            self.refs = [r for r in self.refs if r.episode != index]
            return None
        self._episodes[index] = (episode, qpos, qvel)
        if len(self._episodes) > _EPISODES_KEPT:
            self._episodes.popitem(last=False)
        return self._episodes[index]

    def _segment(self, ref: SegmentRef) -> SegmentData | None:
        found = self._episode(ref.episode)
        if found is None:
            return None
        episode, qpos, qvel = found
        steps = slice(ref.start, ref.start + ref.steps)
        return SegmentData(
            observations=np.asarray(episode.observations[steps], dtype=np.float32).reshape(ref.steps, -1),
            actions=np.asarray(episode.actions[steps], dtype=np.float32).reshape(ref.steps, -1),
            qpos=qpos[steps].copy(),
            qvel=qvel[steps].copy(),
            true_return=float(np.sum(episode.rewards[steps])),
            env_step=ref.env_step,
        )

    def draw(self, n: int, rng: np.random.Generator) -> tuple[list[SegmentRef], list[SegmentData]]:
        """Up to n segments not yet asked about, at random (episodes that cannot be replayed left out)."""
        refs: list[SegmentRef] = []
        segments: list[SegmentData] = []
        while len(segments) < n and len(self.refs) > len(refs):
            chosen = {id(r) for r in refs}
            rest = [r for r in self.refs if id(r) not in chosen]
            picked = rng.choice(len(rest), size=min(n - len(segments), len(rest)), replace=False)
            # In episode order: an episode's segments are made from one replay of it.
            for ref in sorted((rest[int(i)] for i in picked), key=lambda r: r.env_step):
                segment = self._segment(ref)
                if segment is not None:
                    refs.append(ref)
                    segments.append(segment)
        for segment in segments:
            self.passed[segment.env_step] = segment
            self.passed.move_to_end(segment.env_step)
        while len(self.passed) > HELD_OUT:
            self.passed.popitem(last=False)
        return refs, segments

    def take(self, refs: list[SegmentRef]) -> None:
        """These have been asked about: never drawn again."""
        gone = {r.env_step for r in refs}
        self.refs = [r for r in self.refs if r.env_step not in gone]
        for env_step in gone:
            self.passed.pop(env_step, None)

    def unlabelled(self) -> list[SegmentData]:
        """Segments drawn lately and not asked about (none is labelled): for the held-out check."""
        return list(self.passed.values())

    def close(self) -> None:
        self.env.close()


class DatasetLoop:
    """One dataset run on this worker: the queue, the reward ensemble, the lease."""

    def __init__(
        self, *, session_factory: sessionmaker[Session], run_id: int, worker_id: str, config: RunConfig,
        segments: DatasetSegments, clips: ClipWriter, stop: threading.Event, poll_s: float = POLL_S,
    ) -> None:  # fmt: skip
        self.session_factory = session_factory
        self.run_id = run_id
        self.worker_id = worker_id
        self.config = config
        self.segments = segments
        self.clips = clips
        self.stop = stop
        self.poll_s = poll_s
        self.rng = np.random.default_rng(config.seed)
        # Rounds train in the background, as a live run's do: the queue is topped up meanwhile
        # with the ensemble it has. A resumed run starts afresh and trains on the labels so far.
        self.retrainer = retraining.Retrainer(
            RewardEnsemble(*segments.dims, config.reward, seed=config.seed), run_id=run_id, config=config,
            rng=self.rng,
        )  # fmt: skip

    @property
    def ensemble(self) -> RewardEnsemble:
        """The reward ensemble swapped in last: what picks the queries."""
        return self.retrainer.ensemble

    @property
    def steps(self) -> int:
        """The run's progress, in dataset steps asked about."""
        return self.segments.asked * self.config.segment_steps

    def serve(self) -> RunStatus:
        with session_scope(self.session_factory) as session:
            if self.retrainer.start(session):  # resumed: the picks go by the labels given so far
                self.finish_retrain(session, wait=True)
        while True:
            with session_scope(self.session_factory) as session:
                if not store.renew_lease(
                    session, run_id=self.run_id, worker_id=self.worker_id, lease_s=self.config.lease_s,
                    env_steps=self.steps,
                ):  # fmt: skip
                    log.warning("run %s: lease lost, stopping", self.run_id)
                    return RunStatus.running  # another worker owns it now
                reason = self._let_go(session)
                if reason is not None:
                    log.info("run %s: %s: letting it go", self.run_id, reason)
                    # Its clips in flight are written first: the next worker must see every
                    # segment this one asked about, or it asks about them again.
                    self.clips.close()
                    released = store.release_run(
                        session, run_id=self.run_id, worker_id=self.worker_id, env_steps=self.steps
                    )
                    return released or RunStatus.running
                self.finish_retrain(session, wait=False)
                self.top_up(session)
                if self.retrainer.due(session):
                    self.retrainer.start(session)
                if not self.segments and self.clips.in_flight == 0:
                    # Every segment is queued (and written): its clips are served on, no more are made.
                    self.clips.close()
                    store.finish_run(
                        session, run_id=self.run_id, worker_id=self.worker_id, status=RunStatus.done,
                        env_steps=self.steps,
                    )  # fmt: skip
                    log.info("run %s: every segment of the dataset is queued: done", self.run_id)
                    return RunStatus.done
            self.stop.wait(self.poll_s)

    def _let_go(self, session: Session) -> str | None:
        if self.stop.is_set():
            return "the worker stops"
        reason = store.let_go_reason(session, run_id=self.run_id)
        if reason is None and store.should_yield(session, run_id=self.run_id):
            reason = "nobody labels it now and another run has people waiting"
        return reason

    # -- queries --------------------------------------------------------------------------

    def _selection(self) -> str:
        """Random until the reward ensemble has labels to go by; then the run's own rule."""
        return self.config.query_selection if self.retrainer.trained_label_ids else "uniform"

    def top_up(self, session: Session) -> int:
        needed = self.config.queue_size - store.pending_query_count(session, run_id=self.run_id) - self.clips.in_flight
        if needed <= 0:
            return 0
        if self.config.feedback_kind == "rating":
            return self._queue_ratings(needed)
        return self._queue_preferences(needed)

    def _queue_ratings(self, needed: int) -> int:
        needed = min(needed, len(self.segments))
        if needed == 0:
            return 0
        refs, candidates = self.segments.draw(needed * self.config.candidates_multiple, self.rng)
        labelled = self.retrainer.labelled
        chosen, scores = pick_ratings(
            self.ensemble, candidates, needed, self._selection(), self.rng,
            labelled=(labelled.observations, labelled.actions, labelled.ratings)
            if isinstance(labelled, store.RatingLabels) else None,
            n_classes=self.config.n_classes,
        )  # fmt: skip
        self.segments.take([refs[int(i)] for i in chosen])
        for i, score in zip(chosen, scores):
            self.clips.submit(ClipJob("rating", (candidates[int(i)],), float(score)))
        return len(chosen)

    def _queue_preferences(self, needed: int) -> int:
        needed = min(needed, len(self.segments) // 2)
        if needed == 0:
            return 0
        refs, candidates = self.segments.draw(2 * needed * self.config.candidates_multiple, self.rng)
        pairs, scores = pick_pairs(self.ensemble, candidates, needed, self._selection(), self.rng)
        self.segments.take([refs[int(j)] for pair in pairs for j in pair])
        for (a, b), score in zip(pairs, scores):
            self.clips.submit(ClipJob("preference", (candidates[int(a)], candidates[int(b)]), float(score)))
        return len(pairs)

    # -- reward model -----------------------------------------------------------------------

    def finish_retrain(self, session: Session, *, wait: bool) -> bool:
        """Swap in a finished round and log its metrics; False if none was ready."""
        done = self.retrainer.finish(wait=wait)
        if done is None:
            return False
        self.retrainer.log_round(session, done, step=self.steps, unlabelled=self.segments.unlabelled())
        log.info(
            "run %s: reward model on %d labels: loss %.3f, accuracy %.2f (%.1f s)",
            self.run_id, done.report.n_labels, done.report.loss, done.report.accuracy, done.seconds,
        )  # fmt: skip
        return True

    def close(self) -> None:
        self.retrainer.close()


def serve_dataset_run(
    *, session_factory: sessionmaker[Session], run_id: int, worker_id: str, data_dir: Path, stop: threading.Event,
    poll_s: float | None = None,
) -> RunStatus:  # fmt: skip
    """Serve one claimed dataset run until its segments are all queued (done), it is let go
    (queued, paused or stopped) or its lease is lost. A dataset that cannot serve the run
    (gone, or changed since the experiment was made) is DatasetRefused: the run fails with why."""
    with session_scope(session_factory) as session:
        database_url = session.get_bind().url.render_as_string(hide_password=False)
        run = session.get(Run, run_id)
        assert run is not None
        experiment = session.get(Experiment, run.experiment_id)
        assert experiment is not None and experiment.source_dataset is not None
        steps_per_segment = experiment.segment_steps or segment_steps_for(
            experiment.segment_seconds or DEFAULT_SEGMENT_SECONDS, env_dt(experiment.env_id, experiment.env_kwargs)
        )
        config = run_config_from_experiment(experiment, run, segment_steps=steps_per_segment, data_dir=data_dir)
        choice = experiment.source_dataset
        taken = store.query_segment_steps(session, run_id=run_id)
    segments = DatasetSegments(choice, config, taken=taken)
    with session_scope(session_factory) as session:  # its steps are the dataset's, not PPO's
        store.set_total_steps(session, run_id=run_id, total_steps=segments.total * config.segment_steps)
    log.info(
        "run %s: %d of the %d segments of dataset %s (%s) to ask about, states from %s",
        run_id, len(segments), segments.total, segments.source.dataset_id, segments.source.choice,
        segments.source.states,
    )  # fmt: skip
    try:
        clips = ClipWriter(
            database_url=database_url, run_id=run_id, env_id=config.env_id, env_kwargs=config.env_kwargs,
            render=config.render,
        )  # fmt: skip
        with clips:
            loop = DatasetLoop(
                session_factory=session_factory, run_id=run_id, worker_id=worker_id, config=config,
                segments=segments, clips=clips, stop=stop, poll_s=POLL_S if poll_s is None else poll_s,
            )  # fmt: skip
            try:
                return loop.serve()
            finally:
                loop.close()
    finally:
        segments.close()
