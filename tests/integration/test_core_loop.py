"""The whole loop on real parts: the trainer worker process renders clips, a scripted rater
labels them through the HTTP API of the running web app, and the reward model retrains."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.experiments.records import assign, create_participant, create_run
from app.models import Checkpoint, Clip, Experiment, Label, Metric, Run, Segment, utcnow
from app.settings import Settings
from research.participant_client import ParticipantClient, ServedQuery
from tests.conftest import CLASSES, SMALL_CLIPS
from trainer import checkpoints as trainer_checkpoints
from trainer.rl.reward_model import RewardEnsemble

ROOT = Path(__file__).resolve().parents[2]
N_LABELS = 10


def make_experiment(session_factory: sessionmaker[Session], kind: str) -> tuple[int, str]:
    with session_factory() as session:
        condition = (
            RatingCondition(n_classes=len(CLASSES), class_labels=tuple(CLASSES))
            if kind == "rating"
            else PreferenceCondition()
        )
        experiment = Experiment(
            name="integration", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions([condition]), flow="open",
            segment_seconds=1.5, total_steps=16_384,
            queue_size=4, retrain_every=3,
            # Each selection rule in the real loop: disagreement for ratings, entropy for preferences.
            query_selection="disagreement" if kind == "rating" else "entropy",
            trainer_config={
                # One env: the run's 16,384 steps must outlast the rater's 11 answers, whose clips
                # the (niced) clip process renders; at 8 envs a busy machine ended it before them.
                "ppo": {"n_steps": 512, "batch_size": 128, "n_epochs": 2, "n_envs": 1},
                "reward": {"epochs": 10},
                "retrain_idle_s": 0.5,
                "render": SMALL_CLIPS,
            },
        )
        session.add(experiment)
        session.flush()
        run = create_run(session, experiment=experiment, condition=condition)
        participant = create_participant(session, experiment=experiment)
        assign(session, participant=participant, run=run, position=0, started_at=utcnow())
        session.commit()
        return run.id, participant.token


def next_query(participant: ParticipantClient, deadline: float) -> ServedQuery:
    while time.monotonic() < deadline:
        query = participant.next()
        if query is not None:
            return query
        time.sleep(0.1)
    raise AssertionError("no query was served in time")


def answer(kind: str, i: int) -> int | float:
    """The scripted rater's i-th answer: cycles through every value of the condition."""
    if kind == "rating":
        return i % len(CLASSES)
    return (0, 1, 0.5)[i % 3]


@pytest.mark.slow
# Each kind and each database once (pairwise, not all four pairs): each kind's queries and labels
# also run on both databases in tests/app/participants, and the worker's on both in
# tests/trainer and the other integration tests.
@pytest.mark.parametrize(("backend", "kind"), [("sqlite", "rating"), ("postgresql", "preference")],
                         indirect=["backend"])
def test_trainer_learns_from_exactly_the_labels_given_through_the_api(
    settings: Settings, session_factory: sessionmaker[Session], live_server: str, kind: str, tmp_path: Path
) -> None:
    run_id, token = make_experiment(session_factory, kind)
    env = {**os.environ, "MUJOCO_GL": "egl", "DATABASE_URL": settings.database_url, "DATA_DIR": str(settings.data_dir)}
    worker = subprocess.Popen(
        [sys.executable, "-m", "trainer", "--max-runs", "1", "--poll", "0.2"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        deadline = time.monotonic() + 600  # generous: a shared 2-core machine can be slow
        undone_label = None
        with ParticipantClient(f"{live_server}/p/{token}") as participant:
            given = 0
            while given < N_LABELS:
                query = next_query(participant, deadline)
                assert query.kind == kind
                assert len(query.clip_urls) == (1 if kind == "rating" else 2)
                for url in query.clip_urls:
                    clip = participant.media(url)
                    assert clip.content_type == "video/mp4" and clip.content and not clip.partial
                    # A <video> element asks for ranges: the first 100 bytes, of the whole size.
                    head = participant.media(url, first_byte=0, last_byte=99)
                    assert head.partial and head.content == clip.content[:100]
                    assert head.content_range == f"bytes 0-99/{len(clip.content)}"
                result = participant.label(query, answer(kind, given))
                assert result.stored and result.created, result
                given += 1
                if given == 4 and undone_label is None:
                    undone = participant.undo()  # the last label
                    assert undone.undone and undone.client_id == result.client_id
                    undone_label = undone.client_id
                    given -= 1
        output, _ = worker.communicate(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if worker.poll() is None:
            worker.kill()
            worker.communicate()
    assert worker.returncode == 0, output

    with session_factory() as session:
        run = session.get(Run, run_id)
        assert run is not None and run.status == "done", (run and run.error, output)
        assert run.env_steps >= 16_384
        labels = session.scalars(select(Label).where(Label.run_id == run_id)).all()
        kept = sorted(label.id for label in labels if label.undone_at is None)
        undone = [label.id for label in labels if label.client_id == undone_label]
        checkpoints = session.scalars(
            select(Checkpoint).where(Checkpoint.run_id == run_id).order_by(Checkpoint.version)
        ).all()
        labels_used = session.scalars(
            select(Metric.value).where(Metric.run_id == run_id, Metric.name == "labels_used").order_by(Metric.id)
        ).all()
        true_returns = session.scalars(
            select(Metric.value).where(Metric.run_id == run_id, Metric.name == "true_episode_return")
        ).all()

    assert len(kept) == N_LABELS and len(undone) == 1
    # Retrained while the rater labelled, and once more for the last labels.
    versions = [c.version for c in checkpoints]
    assert versions == sorted(set(versions)) and len(versions) >= 2
    final = checkpoints[-1]
    assert sorted(final.label_ids) == kept
    assert final.n_labels == N_LABELS
    assert undone[0] not in final.label_ids
    assert labels_used[-1] == N_LABELS
    assert true_returns, "the env's own episode return is logged for evaluation"
    # The stored checkpoint is a usable reward model and PPO policy, for any worker to resume.
    with session_factory() as session:
        folder = trainer_checkpoints.unpack(session, final, checkpoint_dir=tmp_path / "another-worker")
    state = torch.load(folder / "reward_model.pt", weights_only=False)
    assert RewardEnsemble.from_checkpoint_state(state).predict_reward(
        torch.zeros(2, 17).numpy(), torch.zeros(2, 6).numpy()
    ).shape == (2,)
    assert (folder / "ppo.zip").is_file()
    # The finished policy's video, for the researcher's run page.
    with session_factory() as session:
        (video,) = session.execute(
            select(Clip.n_frames, Clip.fps).join(Segment).where(Segment.run_id == run_id, Segment.purpose == "final")
        ).all()
    assert video.n_frames > 1 and video.fps == 20
