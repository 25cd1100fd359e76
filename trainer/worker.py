"""The trainer worker: claims runs and trains PPO on the learned reward, with people in the loop
(or, for a benchmark's ceiling, on the env's own reward: the same loop, asking nothing).

Between PPO rollouts (and only then) the feedback loop:
  1. retrains the reward ensemble once enough new labels have arrived, and swaps it in;
  2. tops the run's queue of unlabelled queries up: it picks segments by ensemble
     disagreement and hands them to the run's clip process (trainer.clip_writer), which
     renders, encodes and queues them while PPO goes on;
  3. records progress: the run's step count, metrics, the worker's lease.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sqlalchemy.orm import Session, sessionmaker
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from app.db import session_scope
from app.environments import make_env, segment_steps_for
from app.models import Experiment, Run, RunStatus
from app.vocabulary import DEFAULT_SEGMENT_SECONDS, MetricName
from run_settings.run import LEARNED_REWARD, RunConfig, run_config_from_experiment
from run_settings.sections import PPOConfig
from trainer import checkpoints, retraining, store
from trainer.clip_writer import ClipJob, ClipWriter
from trainer.dataset_run import serve_dataset_run
from trainer.heartbeat import Heartbeat
from trainer.rl.envs import PhysicsStateInfo, env_dt, make_vec_env, obs_act_dims
from trainer.rl.learned_reward import (
    LearnedRewardVecEnv,
    RelabellingRolloutBuffer,
    ReturnScaler,
    RewardFn,
    RewardSnapshot,
)
from trainer.rl.exploration import state_entropy_reward
from trainer.rl.ppo import load_ppo, make_ppo, normalize_for_ppo, require_finite, saved_n_envs, use_torch_settings
from trainer.rl.render import SegmentRenderer
from trainer.rl.reward_model import RewardEnsemble
from trainer.rl.recorder import SegmentRecorder
from trainer.rl.segments import SegmentData, load_pool, save_pool
from trainer.rl.queries import pick_pairs, pick_ratings

log = logging.getLogger(__name__)


def default_worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass
class _Progress:
    version: int = 0
    checkpoint_steps: int = 0
    """Env steps at the newest checkpoint."""


HOLD_POLL_S = 2.0
"""How often a run held for its people (FeedbackLoop._hold_for_people) looks again."""

RolloutGate = Callable[["FeedbackLoop", int], None]
"""Called at each rollout end (with the env steps) once the queue is topped up, before the
reward model retrains: a synthetic teacher answers there, so that its labels come at the same
env steps on any machine (research/synthetic.py). People never wait for it: none is set."""


class RunLoop:
    """What happens between the rollouts of any run: its lease, progress and checkpoints, and
    letting it go when asked or needed elsewhere: all a run on the env's own reward needs
    (RunConfig.reward_source "env"); FeedbackLoop adds the rest."""

    def __init__(
        self,
        *,
        session_factory: sessionmaker[Session],
        run_id: int,
        worker_id: str,
        config: RunConfig,
        progress: _Progress,
        checkpoint_options: checkpoints.CheckpointOptions = checkpoints.CheckpointOptions(),
        stop: threading.Event,
    ) -> None:
        self.session_factory = session_factory
        self.run_id = run_id
        self.worker_id = worker_id
        self.config = config
        self.progress = progress
        self.checkpoint_options = checkpoint_options
        self.stop = stop
        self.rng = np.random.default_rng(config.seed)
        self.lease_lost = False
        self.yield_run = False  # set when another run needs this worker more
        # The env's own returns of the episodes that ended in the current rollout.
        self.rollout_returns: list[float] = []

    def between_rollouts(self, model: PPO) -> None:
        require_finite(model)
        steps = int(model.num_timesteps)
        with session_scope(self.session_factory) as session:
            if not self._keep_lease(session, steps):
                return
            self._log_progress(session, model, steps)
            self._feedback(session, model, steps)
            if steps - self.progress.checkpoint_steps >= self.config.checkpoint_every:
                self.save_checkpoint(session, model, steps)
            self.yield_run = self._let_go(session)
            if not self.yield_run:
                self.yield_run = store.should_yield(session, run_id=self.run_id)
                if self.yield_run:
                    log.info("run %s: nobody labels it now and another run has people waiting: yielding", self.run_id)
        if not (self.yield_run or self.lease_lost):
            self._hold_for_people(steps)

    def _feedback(self, session: Session, model: PPO, steps: int) -> None:
        """Labels in, reward model and queries out (FeedbackLoop); on the env's reward, nothing."""

    def _hold_for_people(self, steps: int) -> None:
        """Wait for the run's people (FeedbackLoop); on the env's reward nobody comes."""

    def finish_retrain(self, session: Session, model: PPO, steps: int, *, wait: bool) -> bool:
        """Swap in a finished retraining round (FeedbackLoop); False: none was ready."""
        return False

    def retrain(self, session: Session, model: PPO, steps: int) -> bool:
        """Train on every label given until now (FeedbackLoop); False: nothing new."""
        return False

    def close(self) -> None:
        pass

    def save_checkpoint(self, session: Session, model: PPO, steps: int) -> None:
        """Save the policy, the reward model where it learns one, and what resuming needs, as the
        run's next version.

        A worker that finds the run taken by another (its lease ran out) saves nothing and
        stops, as when a renewal fails: the run's newest version stays the new owner's.
        """
        if not self._keep_lease(session, steps):
            return
        self.progress.version += 1
        self.progress.checkpoint_steps = steps
        directory = checkpoints.version_dir(self.config.checkpoint_dir, self.progress.version)
        shutil.rmtree(directory, ignore_errors=True)  # a version's folder holds this save only
        directory.mkdir(parents=True)
        self._save_files(directory, model)
        try:
            checkpoints.save(
                session,
                options=self.checkpoint_options,
                run_id=self.run_id,
                worker_id=self.worker_id,
                version=self.progress.version,
                directory=directory,
                env_steps=steps,
                label_ids=list(self.trained_label_ids),
            )
        except store.LeaseLost:
            # Taken while the files were written: the folder stays in this worker's cache only.
            self._lose_lease()

    @property
    def trained_label_ids(self) -> tuple[int, ...]:
        """The labels the run's reward model was trained on, as a checkpoint records them: none
        for a run on the env's own reward."""
        return ()

    def _save_files(self, directory: Path, model: PPO) -> None:
        """checkpoints.RUN_FILES: the policy and what else a resumed run needs to go on as if never stopped."""
        model.save(directory / "ppo.zip")  # policy, its optimizer and the step count
        normalization = model.get_vec_normalize_env()
        if normalization is not None:
            normalization.save(str(directory / "vecnormalize.pkl"))  # running obs statistics
        (directory / "rng.json").write_text(json.dumps(self.rng.bit_generator.state))
        torch.save(torch.get_rng_state(), directory / "torch_rng.pt")

    def _keep_lease(self, session: Session, steps: int) -> bool:
        """Renew the lease, recording the step count; False, and the loop stops, if the run is no
        longer this worker's."""
        if store.renew_lease(
            session, run_id=self.run_id, worker_id=self.worker_id, lease_s=self.config.lease_s, env_steps=steps
        ):
            return True
        self._lose_lease()
        return False

    def _let_go(self, session: Session) -> bool:
        """True if the run is to be let go now: a pause or stop was asked, or nobody wants it."""
        reason = store.let_go_reason(session, run_id=self.run_id)
        if reason is not None:
            log.info("run %s: %s: letting it go after a checkpoint", self.run_id, reason)
        return reason is not None

    def _lose_lease(self) -> None:
        log.warning("run %s: lease lost, stopping", self.run_id)
        self.lease_lost = True

    # -- metrics ------------------------------------------------------------------------

    def _log_progress(self, session: Session, model: PPO, steps: int) -> None:
        values: dict[str, float] = {MetricName.ENV_STEPS: float(steps)}
        episodes = list(model.ep_info_buffer or [])
        if episodes:
            # Monitor sits under the reward swap, so these are the env's own returns.
            values[MetricName.TRUE_EPISODE_RETURN] = float(np.mean([e["r"] for e in episodes]))
            values[MetricName.EPISODE_LENGTH] = float(np.mean([e["l"] for e in episodes]))
        if self.rollout_returns:
            values[MetricName.ROLLOUT_TRUE_RETURN] = float(np.mean(self.rollout_returns))
        values[MetricName.ROLLOUT_EPISODES] = float(len(self.rollout_returns))  # last: closes the rollout's row
        self.rollout_returns = []
        store.log_metrics(session, run_id=self.run_id, step=steps, values=values)


class FeedbackLoop(RunLoop):
    """What happens between rollouts of a run on the learned reward: labels in, reward model
    out, queries out."""

    def __init__(
        self,
        *,
        ensemble: RewardEnsemble,
        recorder: SegmentRecorder,
        reward_env: LearnedRewardVecEnv,
        clips: ClipWriter,
        rollout_gate: RolloutGate | None = None,
        trained_label_ids: tuple[int, ...] = (),
        **run: Any,
    ) -> None:
        super().__init__(**run)
        self.rollout_gate = rollout_gate
        self.recorder = recorder
        self.reward_env = reward_env
        self.clips = clips
        # PPO keeps stepping while a round trains; a resumed run goes on from its checkpoint's.
        self.retrainer = retraining.Retrainer(
            ensemble, run_id=self.run_id, config=self.config, rng=self.rng,
            trained_label_ids=trained_label_ids,
        )  # fmt: skip

    @property
    def ensemble(self) -> RewardEnsemble:
        """The reward ensemble swapped in last: what rewards PPO and picks the queries."""
        return self.retrainer.ensemble

    @property
    def trained_label_ids(self) -> tuple[int, ...]:
        return self.retrainer.trained_label_ids

    def learner_reward(self, steps: int) -> RewardFn:
        """What the next rollout is rewarded by: the state-entropy reward while the run explores
        (its first `unsupervised_steps`), the reward model's r̂ after."""
        if steps < self.config.unsupervised_steps:
            return state_entropy_reward
        return RewardSnapshot.from_ensemble(self.ensemble)

    def _feedback(self, session: Session, model: PPO, steps: int) -> None:
        if self.reward_env.reward_fn is state_entropy_reward and steps >= self.config.unsupervised_steps:
            log.info("run %s: explored for %d steps: the reward model's reward takes over", self.run_id, steps)
            self.reward_env.set_reward_fn(self.learner_reward(steps))
        self._top_up_queries(session)
        if self.rollout_gate is not None:
            session.commit()
            self.rollout_gate(self, steps)
        self.finish_retrain(session, model, steps, wait=False)
        if self.retrainer.due(session) and self.retrainer.start(session):
            if self.config.retrain_blocking:
                self.finish_retrain(session, model, steps, wait=True)

    def _hold_for_people(self, steps: int) -> None:
        """Wait, instead of training, while the run's people have started the study but not
        reached it, it has no label yet and its queue is full: PPO would otherwise optimise a
        reward model no label has shaped for as long as they take to arrive (a second
        condition's run, 40 minutes of it in docs/benchmarks.md, "Study replay"), and they would
        find a policy that learnt whatever that model happened to reward. It goes on at its
        first label, when they reach its practice or condition, or when another run needs the
        worker more (it then yields)."""
        held = False
        while not (self.stop.is_set() or self.lease_lost):
            if self.trained_label_ids or self.retrainer.busy:
                break  # labels have come: the common case, decided without a query
            with session_scope(self.session_factory) as session:
                # On the first look between_rollouts has just renewed the lease, topped the
                # queue up and asked whether to yield.
                if held:
                    if not self._keep_lease(session, steps):
                        return
                    self._top_up_queries(session)
                    if self._let_go(session) or store.should_yield(session, run_id=self.run_id):
                        self.yield_run = True
                        return
                if (store.trainable_label_stats(session, run_id=self.run_id)[0] > 0
                        or store.pending_query_count(session, run_id=self.run_id) + self.clips.in_flight
                        < self.config.queue_size
                        or not store.ahead_of_people(session, run_id=self.run_id)):
                    break
            if not held:
                log.info("run %s: queue full, no label yet, its people not here: holding", self.run_id)
                held = True
            self.stop.wait(HOLD_POLL_S)
        if held and not (self.stop.is_set() or self.lease_lost):
            log.info("run %s: its people are here: training on", self.run_id)

    def between_serving_rollouts(self, model: PPO) -> None:
        """Between the rollouts a run past its steps makes for people (`serve_past_budget`): the
        lease, the queue and retraining go on; nothing is logged as a rollout of PPO. It is let go
        as a training run is: asked to, or for a run needed sooner while its people are elsewhere."""
        steps = int(model.num_timesteps)
        with session_scope(self.session_factory) as session:
            if not self._keep_lease(session, steps):
                return
            if self._let_go(session) or store.should_yield(session, run_id=self.run_id):
                self.yield_run = True
                return
            self._top_up_queries(session)
            self.finish_retrain(session, model, steps, wait=False)
            if self.retrainer.due(session):
                self.retrainer.start(session)

    # -- reward model -------------------------------------------------------------------

    def finish_retrain(self, session: Session, model: PPO, steps: int, *, wait: bool) -> bool:
        """Swap in a finished retraining round and checkpoint it; False if none was ready."""
        done = self.retrainer.finish(wait=wait)
        if done is None:
            return False
        # We are between rollouts: the new reward labels the next rollout.
        self.reward_env.set_reward_fn(self.learner_reward(steps))
        self.save_checkpoint(session, model, steps)
        # Candidates are unlabelled until taken: the held-out check of the new model.
        self.retrainer.log_round(session, done, step=steps, unlabelled=self.recorder.newest(500)[1])
        log.info(
            "run %s: reward model v%d on %d labels: loss %.3f, accuracy %.2f (%.1f s)",
            self.run_id, self.progress.version, done.report.n_labels, done.report.loss, done.report.accuracy,
            done.seconds,
        )
        return True

    def retrain(self, session: Session, model: PPO, steps: int) -> bool:
        """Finish any round in progress, then train on every label given until now, and wait.

        For the end of a run, so the final reward model has seen every label. False if
        there was nothing new to train on.
        """
        changed = self.finish_retrain(session, model, steps, wait=True)
        if self.retrainer.start(session):
            changed = self.finish_retrain(session, model, steps, wait=True)
        return changed

    def close(self) -> None:
        self.retrainer.close()

    def _save_files(self, directory: Path, model: PPO) -> None:
        super()._save_files(directory, model)
        torch.save(self.ensemble.checkpoint_state(), directory / "reward_model.pt")
        save_pool(directory / "pool.npz", list(self.recorder.pool))
        if self.reward_env.scaler is not None:
            (directory / "reward_scale.json").write_text(json.dumps(self.reward_env.scaler.state_dict()))

    # -- queries ------------------------------------------------------------------------

    def _top_up_queries(self, session: Session) -> None:
        pending = store.pending_query_count(session, run_id=self.run_id)
        needed = self.config.queue_size - pending - self.clips.in_flight
        if needed > 0:
            self._queue(session, needed)

    def ask(self, n: int) -> int:
        """Queue `n` more queries at once, past the queue's size, while the pool lasts; the number
        queued. For a synthetic teacher whose round is larger than the queue (research/synthetic.py):
        its labels then come at the env step the round opens, whatever the rollout's length."""
        with session_scope(self.session_factory) as session:
            return self._queue(session, n)

    def _queue(self, session: Session, needed: int) -> int:
        if self.config.feedback_kind == "rating":
            return self._queue_ratings(session, needed)
        return self._queue_preferences(session, needed)

    def _queue_ratings(self, session: Session, needed: int) -> int:
        needed = min(needed, len(self.recorder.pool))
        if needed == 0:
            return 0
        offset, candidates = self.recorder.newest(needed * self.config.candidates_multiple)
        labelled = self.retrainer.labelled
        chosen, scores = pick_ratings(
            self.ensemble, candidates, needed, self.config.query_selection, self.rng,
            labelled=(labelled.observations, labelled.actions, labelled.ratings)
            if isinstance(labelled, store.RatingLabels) else None,
            n_classes=self.config.n_classes,
        )  # fmt: skip
        segments = self.recorder.take([offset + int(i) for i in chosen])
        for segment, score in zip(segments, scores):
            self.clips.submit(ClipJob("rating", (segment,), float(score)))
        return len(segments)

    def _queue_preferences(self, session: Session, needed: int) -> int:
        needed = min(needed, len(self.recorder.pool) // 2)
        if needed == 0:
            return 0
        offset, candidates = self.recorder.newest(2 * needed * self.config.candidates_multiple)
        pairs, scores = pick_pairs(self.ensemble, candidates, needed, self.config.query_selection, self.rng)
        segments = self.recorder.take([offset + int(j) for pair in pairs for j in pair])
        for k, score in enumerate(scores):
            self.clips.submit(ClipJob("preference", (segments[2 * k], segments[2 * k + 1]), float(score)))
        return len(pairs)


class _LoopCallback(BaseCallback):
    def __init__(self, loop: RunLoop) -> None:
        super().__init__()
        self.loop = loop

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            episode = info.get("episode")
            if episode is not None:  # Monitor, under the reward swap: the env's own return
                self.loop.rollout_returns.append(float(episode["r"]))
        return not (self.loop.stop.is_set() or self.loop.lease_lost or self.loop.yield_run)

    def _on_rollout_end(self) -> None:
        self.loop.between_rollouts(self.model)  # type: ignore[arg-type]


def record_policy(model: PPO, config: RunConfig, *, seconds: float) -> SegmentData:
    """A deterministic rollout of the policy from a fresh episode, with the states to render it."""
    env = PhysicsStateInfo(make_env(config.env_id, config.env_kwargs))
    obs, _ = env.reset(seed=config.seed + 10_000)
    steps = segment_steps_for(seconds, float(env.unwrapped.dt))  # type: ignore[attr-defined]
    # The policy learnt on normalised observations: show it the same, with the stats frozen.
    normalization = model.get_vec_normalize_env()
    rows = []
    for _ in range(steps):
        seen = normalization.normalize_obs(obs) if normalization is not None else obs
        action, _ = model.predict(seen, deterministic=True)
        next_obs, reward, terminated, truncated, info = env.step(action)
        rows.append((obs, action, reward, info["qpos"], info["qvel"]))
        obs = next_obs
        if terminated or truncated:
            break
    env.close()
    o, a, r, p, v = zip(*rows)
    return SegmentData(
        np.stack(o).astype(np.float32), np.stack(a).astype(np.float32), np.stack(p), np.stack(v),
        true_return=float(np.sum(r)), env_step=int(model.num_timesteps),
    )


def store_final_video(session: Session, *, run_id: int, model: PPO, config: RunConfig, steps: int) -> None:
    """Render what the finished policy does, so researchers can judge tasks without a true reward."""
    segment = record_policy(model, config, seconds=config.final_video_seconds)
    with SegmentRenderer(config.env_id, config.env_kwargs, config.render) as renderer:
        clip = renderer.render_clip(segment.qpos, segment.qvel)
    row = store.save_segment(session, run_id=run_id, segment=segment, purpose="final")
    store.save_clip(session, segment_id=row.id, clip=clip)
    session.commit()


def train_run(
    *,
    session_factory: sessionmaker[Session],
    run_id: int,
    worker_id: str,
    data_dir: Path,
    stop: threading.Event,
    checkpoint_options: checkpoints.CheckpointOptions = checkpoints.CheckpointOptions(),
    rollout_gate: RolloutGate | None = None,
) -> RunStatus:
    """Train one claimed run until its total steps (done), a stop request (queued again) or lost lease."""
    with session_scope(session_factory) as session:
        database_url = session.get_bind().url.render_as_string(hide_password=False)
        run = session.get(Run, run_id)
        assert run is not None
        experiment = session.get(Experiment, run.experiment_id)
        assert experiment is not None
        dt = env_dt(experiment.env_id, experiment.env_kwargs)
        steps_per_segment = experiment.segment_steps or segment_steps_for(
            experiment.segment_seconds or DEFAULT_SEGMENT_SECONDS, dt
        )
        config = run_config_from_experiment(experiment, run, segment_steps=steps_per_segment, data_dir=data_dir)
        learned = config.reward_source == LEARNED_REWARD
        checkpoint = store.latest_checkpoint(session, run_id=run_id)
        # Any worker resumes: the newest version, unpacked into this worker's cache (or its folder).
        resume_from = (
            checkpoints.unpack(
                session, checkpoint, checkpoint_dir=config.checkpoint_dir,
                needed=checkpoints.FILES_NEEDED if learned else checkpoints.RUN_FILES,
            )
            if checkpoint is not None
            else None
        )
        progress = _Progress()
        trained_label_ids: tuple[int, ...] = ()
        if checkpoint is not None:
            progress = _Progress(version=checkpoint.version, checkpoint_steps=checkpoint.env_steps)
            trained_label_ids = tuple(checkpoint.label_ids)

    use_torch_settings(config.ppo)
    ppo = config.ppo
    if resume_from is not None:
        ppo = replace(ppo, n_envs=saved_n_envs(resume_from / "ppo.zip"))
    venv = make_vec_env(config.env_id, config.env_kwargs, seed=config.seed, n_envs=ppo.n_envs)
    run_loop: dict[str, Any] = dict(
        session_factory=session_factory, run_id=run_id, worker_id=worker_id, config=config, progress=progress,
        checkpoint_options=checkpoint_options, stop=stop,
    )
    if not learned:
        return _train_on_env_reward(venv, ppo, resume_from, run_loop)
    obs_dim, act_dim = obs_act_dims(venv)
    recorder = SegmentRecorder(venv, segment_steps=config.segment_steps, pool_size=config.pool_size,
                               steps_seen=progress.checkpoint_steps)
    if resume_from is not None:
        ensemble = RewardEnsemble.from_checkpoint_state(torch.load(resume_from / "reward_model.pt", weights_only=False))
    else:
        ensemble = RewardEnsemble(obs_dim, act_dim, config.reward, seed=config.seed)
    scaler = ReturnScaler(ppo.n_envs, ppo.gamma) if ppo.normalize_reward else None
    reward_env = LearnedRewardVecEnv(recorder, RewardSnapshot.from_ensemble(ensemble), scaler=scaler)
    policy_env = normalize_for_ppo(reward_env, ppo, learned_reward=True)
    if resume_from is not None:
        if isinstance(policy_env, VecNormalize):
            policy_env = VecNormalize.load(str(resume_from / "vecnormalize.pkl"), reward_env)
        if scaler is not None:
            scaler.load_state_dict(json.loads((resume_from / "reward_scale.json").read_text()))
        model = load_ppo(resume_from / "ppo.zip", policy_env, ppo, rollout_buffer_class=RelabellingRolloutBuffer)
        recorder.pool.extend(load_pool(resume_from / "pool.npz"))
        torch.set_rng_state(torch.load(resume_from / "torch_rng.pt"))
    else:
        model = make_ppo(policy_env, ppo, seed=config.seed, rollout_buffer_class=RelabellingRolloutBuffer)
    reward_env.attach(model)

    clips = ClipWriter(
        database_url=database_url, run_id=run_id, env_id=config.env_id, env_kwargs=config.env_kwargs,
        render=config.render,
    )
    with clips:
        loop = FeedbackLoop(
            ensemble=ensemble, recorder=recorder, reward_env=reward_env, clips=clips, rollout_gate=rollout_gate,
            trained_label_ids=trained_label_ids, **run_loop,
        )
        reward_env.set_reward_fn(loop.learner_reward(int(model.num_timesteps)))
        return _learn(loop, model, policy_env, resume_from)


def _train_on_env_reward(venv: VecEnv, ppo: PPOConfig, resume_from: Path | None, run_loop: dict[str, Any]) -> RunStatus:
    """PPO on the env's own reward (RunConfig.reward_source "env"): nothing asked, nothing but the
    policy trained, the rest of the run as any run's."""
    policy_env = normalize_for_ppo(venv, ppo, learned_reward=False)
    if resume_from is not None:
        if isinstance(policy_env, VecNormalize):
            policy_env = VecNormalize.load(str(resume_from / "vecnormalize.pkl"), venv)
        model = load_ppo(resume_from / "ppo.zip", policy_env, ppo)
        torch.set_rng_state(torch.load(resume_from / "torch_rng.pt"))
    else:
        model = make_ppo(policy_env, ppo, seed=run_loop["config"].seed)
    return _learn(RunLoop(**run_loop), model, policy_env, resume_from)


def _learn(loop: RunLoop, model: PPO, policy_env: VecEnv, resume_from: Path | None) -> RunStatus:
    if resume_from is not None:
        loop.rng.bit_generator.state = json.loads((resume_from / "rng.json").read_text())
        log.info("run %s: resumed from checkpoint v%d at %d steps", loop.run_id, loop.progress.version,
                 model.num_timesteps)  # fmt: skip
    try:
        return _learn_and_finish(loop, model, loop.config)
    finally:
        loop.close()
        policy_env.close()  # and the envs under it


def serve_past_budget(loop: FeedbackLoop, model: PPO) -> None:
    """PPO's steps are spent while a participant still needs this run's clips
    (store.clips_needed: they are in its practice round or timed condition, or have yet to reach
    them): keep their clips coming from the final policy, its envs stepped without learning, and
    the reward model retraining on what they give, until nobody needs them. Without this the
    run's queue runs dry, and their condition ends early (app.participants.clock.end_dry). While
    they are elsewhere in the study and its queue is full, it waits for them instead of stepping,
    as a training run does (FeedbackLoop._hold_for_people).

    The envs are stepped below the learned reward and the normalisation (the recorder keeps
    the segments), so PPO's buffer, its step count and its observation statistics stay as
    learnt."""
    recorder = loop.recorder
    normalization = model.get_vec_normalize_env()
    obs = None
    while not (loop.stop.is_set() or loop.lease_lost or loop.yield_run):
        with session_scope(loop.session_factory) as session:
            need = store.clips_needed(session, run_id=loop.run_id)
            elsewhere = need is not None and need.need != store.NEED_NOW
            ready = elsewhere and (store.pending_query_count(session, run_id=loop.run_id) + loop.clips.in_flight
                                   >= loop.config.queue_size)
        if need is None:
            break
        if ready:
            loop.stop.wait(HOLD_POLL_S)  # their clips are queued: nothing to make until they come
        else:
            if obs is None:
                obs = recorder.reset()
                log.info("run %s: its steps are spent and a participant still needs its clips: serving", loop.run_id)
            for _ in range(model.n_steps):
                seen = normalization.normalize_obs(obs) if normalization is not None else obs
                actions, _ = model.predict(seen, deterministic=False)
                obs, _, _, _ = recorder.step(actions)
        loop.between_serving_rollouts(model)


def _goes_on(session: Session, loop: RunLoop, steps: int) -> bool:
    """A run let go (its worker stops, yields, or a researcher asked) is given back, not done, while
    it has steps left, a researcher's pause or stop waits for it, or a participant still needs
    its clips (store.clips_needed): whichever worker takes it next serves them. Marked done, it
    would end their condition early."""
    if steps < loop.config.total_steps:
        return True
    run = session.get(Run, loop.run_id)
    return (run is not None and run.requested is not None) or store.clips_needed(session, run_id=loop.run_id) is not None


def _learn_and_finish(loop: RunLoop, model: PPO, config: RunConfig) -> RunStatus:
    """Learn to the run's total steps, or until stopped, yielded or let go (a pause or stop asked,
    nobody wants it); serve its people past its steps (`serve_past_budget`); then checkpoint and
    hand the run on, or finish it once nobody needs its clips."""
    remaining = config.total_steps - int(model.num_timesteps)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=_LoopCallback(loop), reset_num_timesteps=False)
    steps = int(model.num_timesteps)
    if steps >= config.total_steps and not loop.yield_run and isinstance(loop, FeedbackLoop):
        serve_past_budget(loop, model)
    with session_scope(loop.session_factory) as session:
        if loop.lease_lost:
            return RunStatus.running  # someone else owns it now
        if (loop.stop.is_set() or loop.yield_run) and _goes_on(session, loop, steps):
            # Keep what was learnt so far, so the run resumes here.
            if not loop.finish_retrain(session, model, steps, wait=True):
                loop.save_checkpoint(session, model, steps)
            if loop.lease_lost:
                return RunStatus.running
            released = store.release_run(session, run_id=loop.run_id, worker_id=loop.worker_id, env_steps=steps)
            return released or RunStatus.running  # None: taken meanwhile, someone else owns it
        # The last labels count too: the final reward model has seen every label given.
        if not loop.retrain(session, model, steps):
            loop.save_checkpoint(session, model, steps)
        if loop.lease_lost:
            return RunStatus.running  # taken while saving: the new owner finishes it
        store_final_video(session, run_id=loop.run_id, model=model, config=config, steps=steps)
        # Its last clips are queued before the run is done: a page that finds the run ended and
        # no clip on offer may end a participant's condition (app.participants.clock.end_dry).
        if isinstance(loop, FeedbackLoop):
            loop.clips.close()
        store.finish_run(session, run_id=loop.run_id, worker_id=loop.worker_id, status=RunStatus.done, env_steps=steps)
    return RunStatus.done


def work(
    *,
    session_factory: sessionmaker[Session],
    data_dir: Path,
    stop: threading.Event,
    worker_id: str | None = None,
    poll_s: float = 2.0,
    max_runs: int | None = None,
    lease_s: float = 120.0,
    checkpoint_options: checkpoints.CheckpointOptions = checkpoints.CheckpointOptions(),
    heartbeat_s: float = 5.0,
    rollout_gate: RolloutGate | None = None,
) -> int:
    """Claim and train runs until stopped (or `max_runs` runs have ended, done or failed); a run
    whose experiment takes its clips from a Minari dataset is served from it (trainer.dataset_run).

    Returns the number of runs that ended here; runs given back (stop, yield) don't count.
    Meanwhile a heartbeat every `heartbeat_s` says the worker is alive and what it trains
    (trainer.heartbeat; the dashboard and `python -m app status` show it).
    """
    worker_id = worker_id or default_worker_id()
    trained = 0
    heartbeat = Heartbeat(session_factory, worker_id=worker_id, beat_s=heartbeat_s, lease_s=lease_s).start()
    try:
        while not stop.is_set() and (max_runs is None or trained < max_runs):
            with session_scope(session_factory) as session:
                run = store.claim_run(session, worker_id=worker_id, lease_s=lease_s)
                run_id = run.id if run is not None else None
                from_dataset = run_id is not None and store.source_dataset(session, run_id=run_id) is not None
            if run_id is None:
                stop.wait(poll_s)
                continue
            log.info("worker %s: claimed run %s", worker_id, run_id)
            heartbeat.set_run(run_id)
            try:
                if from_dataset:  # clips of a Minari dataset: no policy to train
                    status = serve_dataset_run(
                        session_factory=session_factory, run_id=run_id, worker_id=worker_id, data_dir=data_dir,
                        stop=stop,
                    )
                else:
                    status = train_run(
                        session_factory=session_factory, run_id=run_id, worker_id=worker_id, data_dir=data_dir,
                        stop=stop, checkpoint_options=checkpoint_options, rollout_gate=rollout_gate,
                    )
                log.info("worker %s: run %s ended as %s", worker_id, run_id, status.value)
            except Exception as exc:
                log.exception("run %s failed", run_id)
                status = RunStatus.failed
                with session_scope(session_factory) as session:
                    store.finish_run(
                        session, run_id=run_id, worker_id=worker_id, status=RunStatus.failed, error=repr(exc)[:2000]
                    )
            heartbeat.set_run(None)
            if status in (RunStatus.done, RunStatus.failed):
                trained += 1
    finally:
        heartbeat.stop()
    return trained

