"""The worker stops cleanly, checkpoints, and another worker, on another host (another, empty
DATA_DIR), resumes the run where it stopped, from the checkpoint in the database."""

from __future__ import annotations

import threading
import time
import uuid
from datetime import timedelta
from pathlib import Path

import pytest
import torch
from fastapi.testclient import TestClient
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition
from app.models import Checkpoint, CheckpointChunk, CheckpointStore, Experiment, Metric, Participant, Run, Segment
from run_settings.sections import PPOConfig
from tests.conftest import EAGER_PPO, SMALL_CLIPS, make_study
from trainer import checkpoints, store, worker
from trainer.checkpoints import CheckpointOptions
from trainer.rl.envs import make_vec_env
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData, load_pool
from trainer.worker import train_run

pytestmark = pytest.mark.slow

KEEP = 2


def make_labelled_run(
    session_factory: sessionmaker[Session], client: TestClient, segment: SegmentData, clip: EncodedClip,
    total_steps: int,
) -> int:
    """A short run with 5 labels already given, so its reward model trains before it stops."""
    study = make_study(session_factory, condition=RatingCondition(n_classes=2), segment=segment, clip=clip)
    with session_factory() as session:
        experiment = session.get(Experiment, study.experiment_id)
        run = session.get(Run, study.run_id)
        assert experiment is not None and run is not None
        experiment.total_steps = run.total_steps = total_steps
        experiment.queue_size, experiment.retrain_every = 2, 5
        experiment.trainer_config = {"ppo": {"n_steps": 512, "batch_size": 128, "n_epochs": 1, **EAGER_PPO}, "render": SMALL_CLIPS}
        session.commit()
    for rating in (0, 1, 1, 0, 1):
        query_id = client.get(f"/api/participant/{study.token}/next").json()["query_id"]
        r = client.post(f"/api/participant/{study.token}/labels",
                        json={"id": uuid.uuid4().hex, "query_id": query_id, "rating": rating})
        assert r.status_code < 300, r.text
    return study.run_id


def reward_weights(session_factory: sessionmaker[Session], checkpoint: Checkpoint, cache: Path) -> list[dict]:
    with session_factory() as session:
        folder = checkpoints.unpack(session, checkpoint, checkpoint_dir=cache)
    return torch.load(folder / "reward_model.pt", weights_only=False)["members"]


def test_a_stopped_run_resumes_on_another_host_from_its_checkpoint(
    session_factory: sessionmaker[Session], client: TestClient, real_segment: SegmentData, real_clip: EncodedClip,
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    run_id = make_labelled_run(session_factory, client, real_segment, real_clip, total_steps=5120)
    options = CheckpointOptions(store=CheckpointStore.database, keep=KEEP)
    host_a, host_b = tmp_path / "host-a", tmp_path / "host-b"
    stop = threading.Event()
    with session_factory() as session:
        assert store.claim_run(session, worker_id="a", lease_s=60).id == run_id
    first = threading.Thread(
        target=train_run,
        kwargs=dict(session_factory=session_factory, run_id=run_id, worker_id="a", data_dir=host_a, stop=stop,
                    checkpoint_options=options),
    )
    first.start()
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        with session_factory() as session:
            if session.get(Run, run_id).env_steps >= 1536:
                break
        time.sleep(0.2)
    stop.set()
    first.join(120)
    assert not first.is_alive()

    with session_factory() as session:
        run = session.get(Run, run_id)
        checkpoint = store.latest_checkpoint(session, run_id=run_id)
        assert run.status == "queued" and run.worker_id is None
        assert checkpoint is not None and checkpoint.env_steps == run.env_steps
        assert checkpoint.store == "database" and checkpoint.n_labels == 5  # its reward model has trained
        stopped_at, stopped_version = run.env_steps, checkpoint.version
        session.expunge(checkpoint)
    assert 1536 <= stopped_at < 5120
    trained = reward_weights(session_factory, checkpoint, tmp_path / "inspect-a")
    assert len(load_pool(checkpoints.version_dir(tmp_path / "inspect-a", stopped_version) / "pool.npz")) > 0

    assert not host_b.exists()
    with session_factory() as session:
        assert store.claim_run(session, worker_id="b", lease_s=60).id == run_id
        # The default number of envs changes meanwhile (an upgrade): the run keeps its own.
        experiment = session.get(Experiment, session.get(Run, run_id).experiment_id)
        experiment.trainer_config = {"ppo": {**experiment.trainer_config["ppo"], "n_envs": 4}}
        session.commit()
    envs_made: list[int] = []

    def counting_envs(*args, **kwargs):  # type: ignore[no-untyped-def]
        envs_made.append(kwargs["n_envs"])
        return make_vec_env(*args, **kwargs)

    monkeypatch.setattr(worker, "make_vec_env", counting_envs)
    status = train_run(session_factory=session_factory, run_id=run_id, worker_id="b", data_dir=host_b,
                       stop=threading.Event(), checkpoint_options=options)
    assert status.value == "done"
    assert envs_made == [PPOConfig().n_envs]
    with session_factory() as session:
        steps = session.scalars(
            select(Metric.step).where(Metric.run_id == run_id, Metric.name == "env_steps").order_by(Metric.id)
        ).all()
        rows = session.scalars(select(Checkpoint).where(Checkpoint.run_id == run_id).order_by(Checkpoint.version)).all()
        with_bytes = set(session.scalars(
            select(CheckpointChunk.checkpoint_id).where(CheckpointChunk.checkpoint_id.in_([r.id for r in rows]))
        ).all())
        for row in rows:
            session.expunge(row)
        assert session.get(Run, run_id).env_steps >= 5120  # whole rollouts: a stop mid-rollout shifts them
    resumed = [step for step in steps if step > stopped_at]
    # The second worker went on from the checkpoint: the same env step, no step count went backwards.
    assert resumed and resumed[0] == stopped_at + 512
    assert steps == sorted(steps)
    versions = [r.version for r in rows]
    assert versions == list(range(1, len(rows) + 1)) and versions[-1] > stopped_version
    # No new labels came: b trained no more, so its final reward model is the one it resumed
    # with, a's weights (not a fresh model's).
    final = rows[-1]
    assert final.label_ids == checkpoint.label_ids
    for got, want in zip(reward_weights(session_factory, final, tmp_path / "inspect-b"), trained, strict=True):
        assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    # Only the newest versions keep their bytes; the others keep their steps and labels.
    assert with_bytes == {r.id for r in rows[-KEEP:]}
    assert all(r.pruned_at is not None and r.env_steps > 0 for r in rows[:-KEEP])
    # b's segments count the run's steps on from the checkpoint, not b's own from 0.
    pool = load_pool(checkpoints.version_dir(tmp_path / "inspect-b", final.version) / "pool.npz")
    assert max(segment.env_step for segment in pool) > 5120 - 512
    # b's DATA_DIR is a cache of the newest version only.
    assert [p.name for p in (host_b / "checkpoints" / f"run-{run_id}").iterdir() if p.is_dir()] == [
        checkpoints.version_dir(Path(), versions[-1]).name
    ]


def test_a_worker_whose_run_was_taken_checkpoints_nothing_more_and_leaves_the_run_to_its_owner(
    session_factory: sessionmaker[Session], client: TestClient, real_segment: SegmentData, real_clip: EncodedClip,
    tmp_path: Path,
) -> None:
    run_id = make_labelled_run(session_factory, client, real_segment, real_clip, total_steps=5120)
    with session_factory() as session:
        experiment = session.get(Experiment, session.get(Run, run_id).experiment_id)
        experiment.trainer_config = {**experiment.trainer_config, "checkpoint_every": 512}  # every rollout
        session.commit()
        assert store.claim_run(session, worker_id="a", lease_s=60).id == run_id
    taken_at: list[int] = []

    def taken_by_b(loop: worker.FeedbackLoop, steps: int) -> None:
        # Between a's renewal and its checkpoint of this rollout: the window a stalled worker
        # leaves when b claims the run after its lease ran out.
        if steps >= 1024 and not taken_at:
            with session_factory() as session:
                session.execute(update(Run).where(Run.id == run_id).values(worker_id="b"))
                session.commit()
            taken_at.append(steps)

    status = train_run(session_factory=session_factory, run_id=run_id, worker_id="a", data_dir=tmp_path / "a",
                       stop=threading.Event(), rollout_gate=taken_by_b)
    assert status.value == "running"  # a stopped and left the run as it was: b's
    with session_factory() as session:
        run = session.get(Run, run_id)
        assert (run.status, run.worker_id) == ("running", "b")
        saved = session.scalars(select(Checkpoint.env_steps).where(Checkpoint.run_id == run_id)).all()
        assert not session.scalars(select(Segment.id).where(Segment.run_id == run_id, Segment.purpose == "final")).all()
    assert saved and taken_at and max(saved) < taken_at[0]  # a's checkpoints from before, none after


def test_a_run_whose_policy_diverges_fails_with_an_error_that_says_so(
    session_factory: sessionmaker[Session], client: TestClient, real_segment: SegmentData, real_clip: EncodedClip,
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With torch's distribution checks off (the default), the rollout end is what stops a
    policy gone NaN: the run fails at once and its error names the cause, instead of training on
    noise to its last step."""
    run_id = make_labelled_run(session_factory, client, real_segment, real_clip, total_steps=5120)
    original = worker.FeedbackLoop.between_rollouts

    def diverging(loop: worker.FeedbackLoop, model) -> None:  # type: ignore[no-untyped-def]
        if model.num_timesteps >= 1024:  # as if the last update had blown the weights up
            with torch.no_grad():
                model.policy.action_net.weight.fill_(float("inf"))
        original(loop, model)

    monkeypatch.setattr(worker.FeedbackLoop, "between_rollouts", diverging)
    ended = worker.work(session_factory=session_factory, data_dir=tmp_path, stop=threading.Event(), worker_id="a",
                        poll_s=0.1, max_runs=1)
    assert ended == 1
    with session_factory() as session:
        run = session.get(Run, run_id)
        assert run.status == "failed"
        assert "PPO diverged: policy parameter action_net.weight is not finite at 1,024 env steps" in (run.error or "")
        assert run.env_steps < 5120


def test_a_run_past_its_steps_serves_clips_until_its_participants_time_is_up(
    session_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    """PPO's steps run out mid-condition (a fast host, a long condition): the participant still
    gets clips, from the final policy, and what they give after trains the final reward model;
    the run ends when their time is up, its step count PPO's. Before, the queue ran dry, the
    condition's clock stood still with no clip on offer, and the participant waited for good."""
    from app.models import Assignment, Clip, Label, Query, utcnow
    from app.participants import flow, labelling
    from app.schemas import LabelIn

    with session_factory() as session:
        participant = _started_one_condition_study(session, name="fast host", practice_queries=0)
        run_id, token = participant.assignments[0].run_id, participant.token
        index = next(s.index for s in flow.stages_of(session, participant) if s.kind == "condition")
        flow.enter_stage(session, participant=participant, index=index, now=utcnow())
        assert store.claim_run(session, worker_id="w", lease_s=60).id == run_id

    result: list[object] = []
    thread = threading.Thread(target=lambda: result.append(train_run(
        session_factory=session_factory, run_id=run_id, worker_id="w", data_dir=tmp_path, stop=threading.Event())))
    thread.start()
    served_past: list[int] = []  # labelled query ids whose segment came after PPO's last step
    deadline = time.monotonic() + 300
    while len(served_past) < 2 and thread.is_alive() and time.monotonic() < deadline:
        with session_factory() as session:
            participant = labelling.get_participant(session, token=token)
            queries = labelling.next_queries(session, participant=participant, now=utcnow()).queries
            if not queries:
                time.sleep(0.2)
                continue
            query = queries[0]
            labelling.submit_label(session, participant=participant, now=utcnow(),
                                   data=LabelIn(id=uuid.uuid4().hex, query_id=query.id, rating=len(served_past) % 2))
            step = session.scalar(select(Segment.env_step).join(Clip, Clip.segment_id == Segment.id)
                                  .join(Query, Query.clip_a_id == Clip.id).where(Query.id == query.id))
            if step > 1024:
                served_past.append(query.id)
    assert len(served_past) == 2, "no clip came from past the run's steps while the condition went on"
    with session_factory() as session:
        assert session.get(Run, run_id).status == "running"  # still serving: the condition goes on
        # Their time is up: the worker finishes the run.
        assignment = session.scalars(select(Assignment).where(Assignment.run_id == run_id)).one()
        assignment.ends_at, assignment.paused_since = utcnow() - timedelta(seconds=1), None
        session.commit()
    thread.join(120)
    assert not thread.is_alive() and [getattr(r, "value", r) for r in result] == ["done"]
    with session_factory() as session:
        run = session.get(Run, run_id)
        assert (run.status, run.env_steps) == ("done", 1024)  # PPO's steps, not those served
        final = store.latest_checkpoint(session, run_id=run_id)
        given = set(session.scalars(select(Label.id).where(Label.run_id == run_id)).all())
        assert set(final.label_ids) == given and len(given) >= 2  # the labels given past the steps trained it


def test_a_run_whose_steps_run_out_in_practice_serves_the_practice_and_then_the_condition(
    session_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    """Issue #27: PPO's steps ran out while the participant was still in practice, the run was
    done, and their condition ended after 25 of its 60 s. Now practice keeps the run serving, its
    condition gets clips past the steps too; a worker stopped meanwhile gives the run back (another
    serves on), and the run is done only once nobody needs its clips."""
    from app.models import Assignment, Clip, Query, utcnow
    from app.participants import flow, labelling
    from app.schemas import LabelIn

    with session_factory() as session:
        participant = _started_one_condition_study(session, name="practice drains", practice_queries=50)
        run_id, token = participant.assignments[0].run_id, participant.token
        stages = flow.stages_of(session, participant)
        practice, labelled = (next(s.index for s in stages if s.kind == kind) for kind in ("practice", "condition"))
        flow.enter_stage(session, participant=participant, index=practice, now=utcnow())
        assert store.claim_run(session, worker_id="w", lease_s=60).id == run_id

    def label_past_the_steps(n: int, thread: threading.Thread) -> list[bool]:
        """Label until `n` clips from past PPO's last step were answered; their practice flags."""
        practice_flags: list[bool] = []
        deadline = time.monotonic() + 300
        while len(practice_flags) < n and thread.is_alive() and time.monotonic() < deadline:
            with session_factory() as session:
                participant = labelling.get_participant(session, token=token)
                queries = labelling.next_queries(session, participant=participant, now=utcnow()).queries
                if not queries:
                    time.sleep(0.2)
                    continue
                result = labelling.submit_label(session, participant=participant, now=utcnow(),
                                                data=LabelIn(id=uuid.uuid4().hex, query_id=queries[0].id, rating=1))
                step = session.scalar(select(Segment.env_step).join(Clip, Clip.segment_id == Segment.id)
                                      .join(Query, Query.clip_a_id == Clip.id).where(Query.id == queries[0].id))
                if step > 1024:
                    practice_flags.append(result.label.practice)
        return practice_flags

    stop = threading.Event()
    result: list[object] = []
    thread = threading.Thread(target=lambda: result.append(train_run(
        session_factory=session_factory, run_id=run_id, worker_id="w", data_dir=tmp_path, stop=stop)))
    thread.start()
    assert label_past_the_steps(2, thread) == [True, True], "practice got no clip from past the run's steps"
    with session_factory() as session:
        assert session.get(Run, run_id).status == "running"  # still serving: practice goes on
        participant = labelling.get_participant(session, token=token)
        flow.enter_stage(session, participant=participant, index=labelled, now=utcnow())
    assert label_past_the_steps(1, thread) == [False], "the condition got no clip from past the run's steps"

    # The worker stops while the condition goes on: the run is given back, not done.
    stop.set()
    thread.join(120)
    assert not thread.is_alive() and [getattr(r, "value", r) for r in result] == ["queued"]
    with session_factory() as session:
        run = session.get(Run, run_id)
        assert (run.status, run.env_steps, run.worker_id) == ("queued", 1024, None)
        assignment = session.scalars(select(Assignment).where(Assignment.run_id == run_id)).one()
        assert assignment.ended_early is None  # its clips never ran out: nothing cut it short
        # Their time is up: the next worker to take the run finishes it at once.
        assignment.ends_at, assignment.paused_since = utcnow() - timedelta(seconds=1), None
        session.commit()
        assert store.claim_run(session, worker_id="w2", lease_s=60).id == run_id
    status = train_run(session_factory=session_factory, run_id=run_id, worker_id="w2", data_dir=tmp_path / "b",
                       stop=threading.Event())
    assert status.value == "done"
    with session_factory() as session:
        assert (session.get(Run, run_id).status, session.get(Run, run_id).env_steps) == ("done", 1024)


def test_a_run_holds_once_its_queue_is_full_until_its_participant_reaches_it(
    session_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    """A participant's second condition: its run fills its queue, then waits instead of training
    PPO on a reward model no label has shaped; it trains on once they reach its condition."""
    from app.conditions import dump_conditions
    from app.experiments.records import assign, create_participant, create_run
    from app.models import Assignment, Query, utcnow
    from app.participants import flow

    first, second = RatingCondition(n_classes=2), RatingCondition(n_classes=3)
    with session_factory() as session:
        experiment = Experiment(
            name="two conditions", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions([first, second]),
            flow="study", practice_queries=0, condition_minutes=30, break_minutes=0,
            questionnaire_after_condition=None, questionnaire_final=None, segment_seconds=1.5,
            total_steps=20_480, queue_size=2,
            trainer_config={"ppo": {"n_steps": 512, "batch_size": 128, "n_epochs": 1, **EAGER_PPO}, "render": SMALL_CLIPS},
        )  # fmt: skip
        session.add(experiment)
        session.flush()
        runs = [create_run(session, experiment=experiment, condition=c) for c in (first, second)]
        participant = create_participant(session, experiment=experiment)
        for position, run in enumerate(runs):
            assign(session, participant=participant, run=run, position=position)
        session.commit()
        later = runs[1].id
        flow.start(session, participant=participant, now=utcnow())
        conditions = [s.index for s in flow.stages_of(session, participant) if s.kind == "condition"]
        flow.enter_stage(session, participant=participant, index=conditions[0], now=utcnow())
        # Another worker has the run they label now; this one takes the later run.
        assert store.claim_run(session, worker_id="other", lease_s=600).id == runs[0].id
        assert store.claim_run(session, worker_id="w", lease_s=600).id == later

    def steps_and_queue() -> tuple[int, int]:
        with session_factory() as session:
            pending = session.scalars(select(Query.id).where(Query.run_id == later, Query.status == "pending")).all()
            return session.get(Run, later).env_steps, len(pending)

    stop = threading.Event()
    thread = threading.Thread(target=train_run, kwargs=dict(
        session_factory=session_factory, run_id=later, worker_id="w", data_dir=tmp_path, stop=stop))
    thread.start()
    try:
        deadline = time.monotonic() + 60
        while steps_and_queue()[1] < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        held_at, queued = steps_and_queue()
        assert queued == 2 and held_at > 0
        time.sleep(3 * worker.HOLD_POLL_S + 2)
        assert steps_and_queue()[0] == held_at  # held: not a step while they are elsewhere
        assert held_at <= 1024  # what filling the queue took, not more

        with session_factory() as session:  # their first condition is over: they reach this one
            participant = session.scalars(select(Assignment).where(Assignment.run_id == later)).one().participant
            flow.enter_stage(session, participant=participant, index=conditions[1], now=utcnow())
        while steps_and_queue()[0] == held_at and time.monotonic() < deadline:
            time.sleep(0.2)
        assert steps_and_queue()[0] > held_at  # training on
    finally:
        stop.set()
        thread.join(120)
    assert not thread.is_alive()


def test_a_run_explores_for_its_unsupervised_steps_then_learns_from_the_reward_model(
    session_factory: sessionmaker[Session], client: TestClient, real_segment: SegmentData, real_clip: EncodedClip,
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The rollouts of a run's first `unsupervised_steps` are rewarded by state entropy, even
    once labels have trained the reward model; every rollout after them by the reward model."""
    from trainer.rl.exploration import state_entropy_reward

    run_id = make_labelled_run(session_factory, client, real_segment, real_clip, total_steps=2048)
    with session_factory() as session:
        experiment = session.get(Experiment, session.get(Run, run_id).experiment_id)
        experiment.trainer_config = {**experiment.trainer_config, "unsupervised_steps": 1024, "retrain_blocking": True}
        session.commit()
    rewarded_by: list[tuple[int, str, int]] = []
    original = worker.FeedbackLoop.between_rollouts

    def recording(loop: worker.FeedbackLoop, model) -> None:  # type: ignore[no-untyped-def]
        used = model.rollout_buffer._reward_fn  # the reward the rollout just ended was labelled by
        kind = "entropy" if used is state_entropy_reward else type(used).__name__
        rewarded_by.append((int(model.num_timesteps), kind, len(loop.trained_label_ids)))
        original(loop, model)

    monkeypatch.setattr(worker.FeedbackLoop, "between_rollouts", recording)
    ended = worker.work(session_factory=session_factory, data_dir=tmp_path, stop=threading.Event(), worker_id="a",
                        poll_s=0.1, max_runs=1)
    assert ended == 1
    assert [(steps, kind) for steps, kind, _ in rewarded_by] == [
        (512, "entropy"), (1024, "entropy"), (1536, "RewardSnapshot"), (2048, "RewardSnapshot"),
    ]
    assert rewarded_by[1][2] == 5  # the labels had trained the reward model while it explored


def _started_one_condition_study(session: Session, *, name: str, practice_queries: int) -> Participant:
    """A study of one 30-minute rating-2 condition whose run has 1,024 steps, and its participant,
    started: a run whose steps run out long before their time is."""
    from app.conditions import dump_conditions
    from app.experiments.records import assign, create_participant, create_run
    from app.models import utcnow
    from app.participants import flow

    condition = RatingCondition(n_classes=2)
    experiment = Experiment(
        name=name, env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions([condition]),
        flow="study", practice_queries=practice_queries, condition_minutes=30, break_minutes=0,
        questionnaire_after_condition=None, questionnaire_final=None, segment_seconds=1.5,
        total_steps=1024, queue_size=2, retrain_every=1,
        trainer_config={"ppo": {"n_steps": 512, "batch_size": 128, "n_epochs": 1, **EAGER_PPO}, "retrain_idle_s": 0.1,
                        "render": SMALL_CLIPS},
    )  # fmt: skip
    session.add(experiment)
    session.flush()
    run = create_run(session, experiment=experiment, condition=condition)
    participant = create_participant(session, experiment=experiment)
    assign(session, participant=participant, run=run, position=0)
    session.commit()
    flow.start(session, participant=participant, now=utcnow())
    return participant
