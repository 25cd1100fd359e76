"""Labelling what others collected, end to end: a Minari dataset the test makes, an experiment that
takes its clips from it, a worker that renders them (no policy trained), scripted raters who
label them through the real web API, the study exported as datasets and fitted offline."""

from __future__ import annotations

import json
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app import cli
from app.arrays import array_from_bytes
from app.conditions import parse_conditions
from app.experiments import dataset_source
from app.experiments.records import assign, create_participant, create_run
from app.main import create_app
from app.models import Clip, Experiment, Label, Metric, Query, Run, Segment, utcnow
from app.settings import Settings
from app.vocabulary import MetricName
from research.offline_fit import fit
from research.participant_client import ParticipantClient
from research.teachers import PreferenceTeacher, RatingRange, RatingTeacher, ScriptedRater, label_queries
from tests.minari_data import make_dataset
from trainer import dataset_run, worker
from trainer.rl.render import decode_mp4

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]


STEPS = 20  # per segment: 1 s of HalfCheetah
EPISODES, EPISODE_STEPS = 4, 100  # 20 segments
QUEUE = 4
RETRAIN_EVERY = 4
RANGE = RatingRange(-0.8, 0.4)  # random HalfCheetah behaviour, over 4 classes (tests/research/test_offline_fit.py)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("minari")
    make_dataset(root, "tests/cheetah-v0", episodes=EPISODES, steps=EPISODE_STEPS)
    make_dataset(root, "tests/cheetah-replay-v0", episodes=EPISODES, steps=EPISODE_STEPS, states=False)
    return root


@pytest.fixture
def local(root: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    monkeypatch.setattr(dataset_run, "POLL_S", 0.2)
    return root


@pytest.fixture
def shell(settings: Settings, monkeypatch: pytest.MonkeyPatch) -> Settings:
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    return settings


def create_experiment(tmp_path: Path, capsys: pytest.CaptureFixture[str], source: str, conditions: list[dict]) -> int:
    """The experiment through the researcher's command line, from a YAML file."""
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump({
        "name": "Cheetah clips from a dataset", "env_id": "HalfCheetah-v5", "flow": "open", "segment_steps": STEPS,
        "queue_size": QUEUE, "retrain_every": RETRAIN_EVERY, "conditions": conditions, "source_dataset": source,
        "instructions": "Rate how well the cheetah runs forward.",
        "trainer_config": {"render": {"width": 64, "height": 64}},  # the same pipeline, fewer pixels to draw
    }))  # fmt: skip
    capsys.readouterr()
    assert cli.main(["experiments", "create", "--file", str(path), "--json"]) == 0
    return int(json.loads(capsys.readouterr().out)["id"])


def start_people(session_factory: sessionmaker[Session], experiment_id: int) -> list[tuple[int, str]]:
    """One run per condition, each with one participant labelling it now: (run id, token)."""
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        assert experiment is not None
        out = []
        for condition in parse_conditions(experiment.conditions):
            run = create_run(session, experiment=experiment, condition=condition)
            person = create_participant(session, experiment=experiment)
            assign(session, participant=person, run=run, position=0, started_at=utcnow())
            out.append((run.id, person.token))
        session.commit()
        return out


def finished(session_factory: sessionmaker[Session], run_id: int) -> bool:
    """The run is done and every query of it answered (a failed run fails the test, saying why)."""
    with session_factory() as session:
        run = session.get(Run, run_id)
        assert run is not None
        assert run.status != "failed", run.error
        unanswered = session.scalar(
            select(func.count(Query.id)).where(Query.run_id == run_id, Query.status != "answered")
        )
        return run.status == "done" and not unanswered


@pytest.fixture
def workers(session_factory: sessionmaker[Session], tmp_path: Path) -> Iterator[Callable[[str], threading.Event]]:
    """Start a worker (`workers(name)`, returns its stop event); all are stopped at the end."""
    started: list[tuple[threading.Thread, threading.Event]] = []

    def start(name: str) -> threading.Event:
        stop = threading.Event()
        thread = threading.Thread(
            target=worker.work, name=f"worker-{name}",
            kwargs=dict(session_factory=session_factory, data_dir=tmp_path / "data" / name, stop=stop,
                        worker_id=name, poll_s=0.2, heartbeat_s=1.0),
        )  # fmt: skip
        thread.start()
        started.append((thread, stop))
        return stop

    yield start
    for thread, stop in started:
        stop.set()
        thread.join(60)
        assert not thread.is_alive()


def retrained(session_factory: sessionmaker[Session], run_id: int) -> bool:
    with session_factory() as session:
        return session.scalar(
            select(func.count(Metric.id)).where(Metric.run_id == run_id, Metric.name == MetricName.REWARD_LOSS)
        ) > 0


def label(client: TestClient, token: str, session_factory: sessionmaker[Session], run_id: int, *,
          max_labels: int | None = None, wait_for_model: int | None = None, deadline_s: float = 600) -> int:  # fmt: skip
    """A scripted rater answers by the true return until the run is done and all is answered (or
    `max_labels`); returns its labels. `wait_for_model`: after that many answers it waits for
    the reward model's first round (which a fast rater would otherwise outrun)."""
    rater = ScriptedRater(rating=RatingTeacher(RANGE), preference=PreferenceTeacher())
    started = time.monotonic()

    def allowance() -> int | None:
        if wait_for_model is None or retrained(session_factory, run_id):
            return None
        return wait_for_model

    with ParticipantClient(f"/p/{token}", http=client) as participant:
        participant.start()
        stats = label_queries(
            participant, session_factory, rater, rng=np.random.default_rng(0), max_labels=max_labels,
            done=lambda: finished(session_factory, run_id) or time.monotonic() - started > deadline_s,
            allowance=allowance,
        )  # fmt: skip
    assert stats.stopped in ("done", "max_labels") and time.monotonic() - started <= deadline_s
    return stats.labels


def dataset_segments(name: str) -> dict[int, dict[str, np.ndarray | float]]:
    """Every segment of the dataset by its env_step (its end, counted over the episodes), as read
    from the dataset itself: observations, actions, rewards summed, and the states in its infos."""
    _, dataset = dataset_source.open_dataset(name)
    out: dict[int, dict[str, np.ndarray | float]] = {}
    offset = 0
    for episode in dataset_source.episodes(dataset, list(range(EPISODES))):
        for start in range(0, len(episode) - STEPS + 1, STEPS):
            steps = slice(start, start + STEPS)
            out[offset + start + STEPS] = {
                "observations": episode.observations[steps], "actions": episode.actions[steps],
                "true_return": float(np.sum(episode.rewards[steps])),
                **({"qpos": episode.infos["qpos"][steps], "qvel": episode.infos["qvel"][steps]} if episode.infos else {}),
            }  # fmt: skip
        offset += len(episode)
    return out


def check_segments(session: Session, run_id: int, truth: dict[int, dict[str, np.ndarray | float]]) -> list[Segment]:
    """The run's segments are the dataset's, each once, with its arrays and true return; each has
    a real clip of its steps."""
    segments = list(session.scalars(select(Segment).where(Segment.run_id == run_id).order_by(Segment.id)))
    assert all(s.purpose == "query" for s in segments)  # no policy, so no final video
    assert len({s.env_step for s in segments}) == len(segments) and {s.env_step for s in segments} <= set(truth)
    for segment in segments:
        want = truth[segment.env_step]
        np.testing.assert_array_equal(array_from_bytes(segment.observations), np.asarray(want["observations"], np.float32))
        np.testing.assert_array_equal(array_from_bytes(segment.actions), want["actions"])
        np.testing.assert_allclose(array_from_bytes(segment.qpos), want["qpos"], atol=1e-9)
        np.testing.assert_allclose(array_from_bytes(segment.qvel), want["qvel"], atol=1e-9)
        assert segment.true_return == pytest.approx(want["true_return"]) and segment.n_steps == STEPS
    clip = session.scalars(select(Clip).join(Segment, Segment.id == Clip.segment_id).where(Segment.run_id == run_id)).first()
    assert clip is not None and clip.n_frames == STEPS and clip.fps == 20.0  # HalfCheetah: every step a frame
    assert decode_mp4(clip.video).shape[0] == STEPS
    return segments


def test_a_minari_dataset_labelled_end_to_end(
    shell: Settings, session_factory: sessionmaker[Session], local: Path, tmp_path: Path,
    workers: Callable[[str], threading.Event], capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    experiment_id = create_experiment(
        tmp_path, capsys, "tests/cheetah-v0",
        [{"kind": "rating", "n_classes": 4, "class_labels": ["very bad", "bad", "good", "very good"]},
         {"kind": "preference"}],
    )  # fmt: skip
    (rating_run, rating_token), (preference_run, preference_token) = start_people(session_factory, experiment_id)
    workers("a")
    app = create_app(shell)
    with TestClient(app) as client:
        rated = label(client, rating_token, session_factory, rating_run, wait_for_model=RETRAIN_EVERY)
        compared = label(client, preference_token, session_factory, preference_run, wait_for_model=RETRAIN_EVERY)
    app.state.engine.dispose()
    segments_in_dataset = EPISODES * EPISODE_STEPS // STEPS
    assert (rated, compared) == (segments_in_dataset, segments_in_dataset // 2)

    truth = dataset_segments("tests/cheetah-v0")
    with session_factory() as session:
        for run_id, kind in ((rating_run, "rating"), (preference_run, "preference")):
            run = session.get(Run, run_id)
            assert run is not None and run.status == "done"
            assert run.env_steps == run.total_steps == segments_in_dataset * STEPS  # counted in the dataset's steps
            assert len(check_segments(session, run_id, truth)) == segments_in_dataset  # every segment, once
            queries = list(session.scalars(select(Query).where(Query.run_id == run_id).order_by(Query.id)))
            assert {q.kind for q in queries} == {kind}
            # Random until the reward ensemble has labels to go by; then by its disagreement.
            assert all(q.score == 0.0 for q in queries[:QUEUE])
            assert any(q.score is not None and q.score > 0 for q in queries[QUEUE:])
            losses = session.scalars(select(Metric.value).where(Metric.run_id == run_id,
                                                                Metric.name == MetricName.REWARD_LOSS)).all()  # fmt: skip
            assert losses  # the rounds run beside the queue; the last may end after the run
        assert session.scalar(select(func.count(Label.id))) == rated + compared

    out = tmp_path / "study-dataset"
    capsys.readouterr()
    assert cli.main(["export", "dataset", str(experiment_id), "--out", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0] == f"{rated + compared} labels, {2 * segments_in_dataset} segments"
    report = fit(out, seed=0)
    by_name = {c.condition: c for c in report.conditions}
    assert set(by_name) == {"rating-4", "preference"}
    assert by_name["rating-4"].labels == rated and by_name["preference"].labels == compared
    assert by_name["rating-4"].spearman is not None and by_name["rating-4"].held_out > 0


def test_a_dataset_without_states_is_replayed_and_a_stopped_run_goes_on_where_it_was(
    shell: Settings, session_factory: sessionmaker[Session], local: Path, tmp_path: Path,
    workers: Callable[[str], threading.Event], capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    """The states replayed from the episodes' seeds are those the other dataset stores; a worker
    stopped halfway gives the run back, and the next asks only about the segments left."""
    folder = local / "tests" / "cheetah-replay-v0"
    experiment_id = create_experiment(tmp_path, capsys, str(folder), [{"kind": "rating", "n_classes": 2}])
    ((run_id, token),) = start_people(session_factory, experiment_id)
    stop_a = workers("a")
    app = create_app(shell)
    with TestClient(app) as client:
        first = label(client, token, session_factory, run_id, max_labels=10)
        stop_a.set()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with session_factory() as session:
                if session.scalar(select(Run.status).where(Run.id == run_id)) == "queued":
                    break
            time.sleep(0.2)
        with session_factory() as session:
            run = session.get(Run, run_id)
            assert run is not None and run.status == "queued" and run.worker_id is None
            asked_before = session.scalar(select(func.count(Segment.id)).where(Segment.run_id == run_id))
        assert 10 <= asked_before < EPISODES * EPISODE_STEPS // STEPS
        workers("b")
        rest = label(client, token, session_factory, run_id)
    app.state.engine.dispose()
    truth = dataset_segments("tests/cheetah-v0")  # the same episodes, with their states stored
    with session_factory() as session:
        assert len(check_segments(session, run_id, truth)) == EPISODES * EPISODE_STEPS // STEPS
        assert session.scalar(select(Run.status).where(Run.id == run_id)) == "done"
    assert first + rest == EPISODES * EPISODE_STEPS // STEPS


def test_a_dataset_gone_since_the_experiment_was_made_fails_its_run_saying_why(
    shell: Settings, session_factory: sessionmaker[Session], local: Path, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    make_dataset(local, "tests/short-lived-v0", episodes=1, steps=40)
    experiment_id = create_experiment(tmp_path, capsys, "tests/short-lived-v0", [{"kind": "rating", "n_classes": 2}])
    ((run_id, _),) = start_people(session_factory, experiment_id)
    shutil.rmtree(local / "tests" / "short-lived-v0")
    ended = worker.work(session_factory=session_factory, data_dir=tmp_path / "data", stop=threading.Event(),
                        worker_id="a", poll_s=0.1, max_runs=1)  # fmt: skip
    assert ended == 1
    with session_factory() as session:
        run = session.get(Run, run_id)
        assert run is not None and run.status == "failed"
        assert "no Minari dataset tests/short-lived-v0" in (run.error or "")
        assert session.scalar(select(func.count(Segment.id)).where(Segment.run_id == run_id)) == 0
