"""The study as datasets: exported, loaded back with `datasets` and `minari`, compared with the database."""

from __future__ import annotations

import io
import os
import sys
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import datasets
import gymnasium
import minari
import numpy as np
import pyarrow
import pyarrow.parquet
import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app import cli
from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.errors import Invalid
from app.experiments.records import create_run
from app.export import feedback_dataset, tables
from app.export.feedback_dataset import MissingExtra, write_dataset
from app.models import Clip, EnrolmentLink, Experiment, Label, Participant, Query, Segment
from app.settings import Settings
from research.harness import record_segment
from trainer import store
from app.arrays import array_from_bytes
from trainer.rl.segments import SegmentData


T0 = datetime(2024, 5, 1, 10, 0, tzinfo=timezone.utc)
CLASSES = ("very bad", "bad", "good", "very good")


@pytest.fixture(scope="module")
def segments() -> list[SegmentData]:
    """Real segments, each different, so that a segment swapped for another shows."""
    return [record_segment(seed=seed, steps=20) for seed in range(6)]


@dataclass(frozen=True)
class Built:
    experiment_id: int
    label_ids: list[int]


def _clip(session: Session, run_id: int, segment: SegmentData) -> int:
    row = store.save_segment(session, run_id=run_id, segment=segment)
    clip = Clip(segment_id=row.id, video=b"x", fps=20, n_frames=20, width=8, height=8)
    session.add(clip)
    session.flush()
    return clip.id


def build(
    session_factory: sessionmaker[Session], segments: list[SegmentData], conditions: list[RatingCondition | PreferenceCondition]
) -> Built:
    """An experiment with an enrolment link; per condition a run, and per participant labels of
    every kind: answers, a skip, "can't tell", one taken back, a practice one."""
    with session_factory() as session:
        experiment = Experiment(
            name="dataset test", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions(conditions),
            total_steps=4000, instructions="Reward **running forward**.",
        )  # fmt: skip
        session.add(experiment)
        session.flush()
        session.add(EnrolmentLink(experiment_id=experiment.id, slug=f"s{experiment.id}", cap=10, parameters=["PROLIFIC_PID"]))
        people = [
            Participant(token=f"t{experiment.id}-{i}", code=f"C{experiment.id}P{i}", experiment_id=experiment.id,
                        external_id=f"pid-{i}", url_params={"PROLIFIC_PID": f"pid-{i}"})
            for i in range(2)
        ]  # fmt: skip
        people.append(Participant(token=f"t{experiment.id}-x", code=f"C{experiment.id}PX", experiment_id=experiment.id))
        session.add_all(people)
        session.flush()
        label_ids = []
        n = 0
        for condition in conditions:
            run = create_run(session, experiment=experiment, condition=condition)
            if condition.kind == "rating":
                answers = [{"rating": 2}, {"rating": 0}, {"skipped": True}, {"cant_tell": True},
                           {"rating": 3, "undone_at": T0}, {"rating": 1, "practice": True}]  # fmt: skip
            else:
                answers = [{"preference": 0.0}, {"preference": 1.0}, {"preference": 0.5}, {"skipped": True},
                           {"cant_tell": True}, {"preference": 1.0, "undone_at": T0}]  # fmt: skip
            for i, answer in enumerate(answers):
                a = _clip(session, run.id, segments[n % len(segments)])
                b = _clip(session, run.id, segments[(n + 1) % len(segments)]) if condition.kind != "rating" else None
                n += 1
                query = Query(run_id=run.id, kind=condition.kind, status="answered", clip_a_id=a, clip_b_id=b)
                session.add(query)
                session.flush()
                label = Label(
                    client_id=f"c{query.id}", query_id=query.id, participant_id=people[i % 3].id, run_id=run.id,
                    shown_at=T0, answered_at=T0 + timedelta(seconds=i + 1), response_ms=1000.0 * (i + 1), **answer,
                )  # fmt: skip
                session.add(label)
                session.flush()
                label_ids.append(label.id)
        session.commit()
        return Built(experiment.id, label_ids)


@pytest.fixture
def minari_root(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Minari reads MINARI_DATASETS_PATH when it looks a dataset up; each test sets it itself."""
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    yield


def _load(out: Path) -> list[dict]:
    rows = datasets.load_dataset("parquet", data_files=str(out / "feedback.parquet"), split="train")
    assert rows.features["observations_a"].feature.feature.dtype == "float32"
    assert rows.features["qpos_b"].feature.feature.dtype == "float64"
    return list(rows)


def _check_against_database(
    session_factory: sessionmaker[Session], built: Built, out: Path, monkeypatch: pytest.MonkeyPatch
) -> list[dict]:
    """Every label and every array of the export is the database's."""
    rows = _load(out)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out / "minari"))
    episodes = minari.load_dataset(feedback_dataset.minari_id(built.experiment_id))
    episode_metadata = list(episodes.storage.get_episode_metadata(range(episodes.total_episodes)))
    with session_factory() as session:
        assert [int(r["label_id"]) for r in rows] == sorted(built.label_ids)
        for row in rows:
            label = session.get(Label, int(row["label_id"]))
            assert label is not None
            participant = session.get(Participant, label.participant_id)
            assert participant is not None
            query = session.get(Query, label.query_id)
            assert query is not None
            assert row["participant_code"] == participant.code
            assert row["external_id"] == participant.external_id
            assert row["url_PROLIFIC_PID"] == (participant.url_params or {}).get("PROLIFIC_PID")
            for column in ("rating", "preference", "response_ms", "skipped", "cant_tell", "practice", "undone_at",
                           "answered_at", "attention_check"):  # fmt: skip
                assert row[column] == getattr(label, column), column
            if label.rating is not None:
                assert row["rating_label"] == CLASSES[label.rating]
            for side, clip_id in (("a", query.clip_a_id), ("b", query.clip_b_id)):
                if clip_id is None:
                    assert row[f"segment_id_{side}"] is None and row[f"observations_{side}"] is None
                    continue
                clip = session.get(Clip, clip_id)
                assert clip is not None
                segment = session.get(Segment, clip.segment_id)
                assert segment is not None
                assert int(row[f"segment_id_{side}"]) == segment.id
                assert row[f"true_return_{side}"] == pytest.approx(segment.true_return)
                for name in feedback_dataset.ARRAYS:
                    np.testing.assert_array_equal(np.array(row[f"{name}_{side}"]), array_from_bytes(getattr(segment, name)))
                # The same segment is the Minari episode the row names.
                episode = episodes[int(row[f"episode_{side}"])]
                assert episode_metadata[episode.id]["segment_id"] == segment.id
                observations = array_from_bytes(segment.observations)
                np.testing.assert_array_equal(episode.observations[:-1], observations)
                np.testing.assert_array_equal(episode.actions, array_from_bytes(segment.actions))
                np.testing.assert_array_equal(episode.infos["qpos"][:-1], array_from_bytes(segment.qpos))
                np.testing.assert_array_equal(episode.infos["qvel"][:-1], array_from_bytes(segment.qvel))
                # What was replayed agrees with what was recorded.
                np.testing.assert_allclose(episode.observations[1:-1], observations[1:], rtol=1e-4, atol=1e-4)
                assert float(np.sum(episode.rewards)) == pytest.approx(segment.true_return, rel=1e-4, abs=1e-4)
                assert episode.truncations[-1] and not episode.terminations.any()
    env = episodes.recover_environment()
    assert env.spec is not None and env.spec.id == "HalfCheetah-v5"
    assert env.observation_space.shape == episodes.observation_space.shape
    env.close()
    return rows


def test_a_rating_study_round_trips(
    session_factory: sessionmaker[Session], segments: list[SegmentData], tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, minari_root: None,
) -> None:  # fmt: skip
    built = build(session_factory, segments, [RatingCondition(n_classes=4, class_labels=CLASSES)])
    with session_factory() as session:
        written = write_dataset(session, experiment_id=built.experiment_id, out=tmp_path / "ds")
    assert (written.labels, written.episodes) == (6, 6)
    assert "MINARI_DATASETS_PATH" not in os.environ  # set for the export only
    rows = _check_against_database(session_factory, built, tmp_path / "ds", monkeypatch)
    skipped = [r for r in rows if r["skipped"]]
    assert len(skipped) == 1 and skipped[0]["rating"] is None and skipped[0]["observations_a"] is not None


def test_a_preference_study_round_trips_both_sides(
    session_factory: sessionmaker[Session], segments: list[SegmentData], tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, minari_root: None,
) -> None:  # fmt: skip
    built = build(session_factory, segments, [PreferenceCondition()])
    monkeypatch.setattr(tables, "CHUNK_ROWS", 4)  # labels and episodes written in several batches
    with session_factory() as session:
        written = write_dataset(session, experiment_id=built.experiment_id, out=tmp_path / "ds")
    assert (written.labels, written.episodes) == (6, 12)
    rows = _check_against_database(session_factory, built, tmp_path / "ds", monkeypatch)
    assert sorted(r["preference"] for r in rows if r["preference"] is not None) == [0.0, 0.5, 1.0, 1.0]
    assert sum(r["cant_tell"] for r in rows) == 1 and sum(r["skipped"] for r in rows) == 1


def test_the_parquet_file_is_the_one_datasets_writes_one_row_group_a_batch(
    session_factory: sessionmaker[Session], segments: list[SegmentData], tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, minari_root: None,
) -> None:  # fmt: skip
    """Written batch by batch, not through `Dataset.to_parquet`: the same table, schema and
    metadata as `datasets` writes of those rows; a row group per batch of labels."""
    built = build(session_factory, segments, [RatingCondition(n_classes=4, class_labels=CLASSES), PreferenceCondition()])
    monkeypatch.setattr(tables, "CHUNK_ROWS", 5)
    with session_factory() as session:
        write_dataset(session, experiment_id=built.experiment_id, out=tmp_path / "ds")
    ours = tmp_path / "ds" / "feedback.parquet"
    assert [g.num_rows for g in map(pyarrow.parquet.ParquetFile(ours).metadata.row_group, range(3))] == [5, 5, 2]
    rows = datasets.load_dataset("parquet", data_files=str(ours), split="train", cache_dir=str(tmp_path / "cache"))
    theirs = tmp_path / "theirs.parquet"
    rows.to_parquet(str(theirs))
    table, expected = pyarrow.parquet.read_table(ours), pyarrow.parquet.read_table(theirs)
    assert table.equals(expected, check_metadata=True)
    assert pyarrow.parquet.read_metadata(ours).metadata == pyarrow.parquet.read_metadata(theirs).metadata


def test_the_card_and_a_choice_of_conditions(
    session_factory: sessionmaker[Session], segments: list[SegmentData], tmp_path: Path, minari_root: None
) -> None:
    built = build(session_factory, segments, [RatingCondition(n_classes=4, class_labels=CLASSES), PreferenceCondition()])
    with session_factory() as session:
        written = write_dataset(session, experiment_id=built.experiment_id, out=tmp_path / "ds", conditions=["preference"])
        with pytest.raises(Invalid, match="no condition rating-2"):
            write_dataset(session, experiment_id=built.experiment_id, out=tmp_path / "no", conditions=["rating-2"])
    assert written.labels == 6
    rows = _load(tmp_path / "ds")
    assert {r["condition"] for r in rows} == {"preference"}
    card = (tmp_path / "ds" / "README.md").read_text()
    for text in ("HalfCheetah-v5", f"gymnasium {gymnasium.__version__}", feedback_dataset.software_version(),
                 "`preference`", "data_files: feedback.parquet", "running forward", written.minari_id):  # fmt: skip
        assert text in card
    classes = card.split("## Classes", 1)[1].split("##", 1)[0]
    assert "`preference`" in classes and "very bad" not in classes  # the rating condition was left out
    # The card's own front matter is enough for `load_dataset(folder)`.
    assert len(datasets.load_dataset(str(tmp_path / "ds"), split="train")) == 6


def test_a_study_without_labels(
    session_factory: sessionmaker[Session], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, minari_root: None
) -> None:
    built = build(session_factory, [], [])
    with session_factory() as session:
        written = write_dataset(session, experiment_id=built.experiment_id, out=tmp_path / "ds")
    assert (written.labels, written.episodes) == (0, 0)
    # `datasets` loads no empty split; the file has the columns and no rows.
    table = pyarrow.parquet.read_table(tmp_path / "ds" / "feedback.parquet")
    assert table.num_rows == 0 and "observations_a" in table.column_names
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "ds" / "minari"))
    assert minari.load_dataset(written.minari_id).total_episodes == 0


def test_the_command_line(
    settings: Settings, session_factory: sessionmaker[Session], segments: list[SegmentData], tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], minari_root: None,
) -> None:  # fmt: skip
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    monkeypatch.chdir(tmp_path)  # a relative --out
    built = build(session_factory, segments, [RatingCondition(n_classes=4, class_labels=CLASSES), PreferenceCondition()])
    args = ["export", "dataset", str(built.experiment_id), "--conditions", "rating-4", "--out", "ds"]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "6 labels, 6 segments" in out and "ds/feedback.parquet" in out
    assert len(_load(tmp_path / "ds")) == 6
    assert cli.main(["export", "dataset", "--out", str(tmp_path / "x")]) == 2
    assert "needs the experiment" in capsys.readouterr().err


def test_the_download(
    researcher_client: TestClient, session_factory: sessionmaker[Session], segments: list[SegmentData],
    minari_root: None,
) -> None:  # fmt: skip
    built = build(session_factory, segments, [PreferenceCondition()])
    response = researcher_client.get(f"/experiments/{built.experiment_id}/export/dataset.zip")
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/zip"
    names = zipfile.ZipFile(io.BytesIO(response.content)).namelist()
    assert "README.md" in names and "feedback.parquet" in names
    assert any(n.startswith(f"minari/{feedback_dataset.minari_id(built.experiment_id)}/") for n in names)
    page = researcher_client.get(f"/experiments/{built.experiment_id}")
    assert f"/experiments/{built.experiment_id}/export/dataset.zip" in page.text
    assert "<td>researcher</td><td>dataset</td>" in page.text  # the export log
    dashboard = researcher_client.get(f"/experiments/{built.experiment_id}/dashboard")
    assert f"/experiments/{built.experiment_id}/export/dataset.zip" in dashboard.text
    researcher_client.cookies.clear()
    assert researcher_client.get(f"/experiments/{built.experiment_id}/export/dataset.zip").status_code == 401


@pytest.mark.parametrize("missing", ["datasets", "minari", "h5py"])
def test_without_the_libraries_the_export_says_what_to_install(
    missing: str, researcher_client: TestClient, settings: Settings, session_factory: sessionmaker[Session],
    segments: list[SegmentData], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    built = build(session_factory, segments, [PreferenceCondition()])
    monkeypatch.setitem(sys.modules, missing, None)  # `import` of it now raises ImportError
    with pytest.raises(MissingExtra, match=rf"needs {missing}: pip install 'rbrl-studio\[datasets\]'"):
        feedback_dataset.require_libraries()
    response = researcher_client.get(f"/experiments/{built.experiment_id}/export/dataset.zip")
    assert response.status_code == 501
    assert response.json()["code"] == "extra_not_installed"
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    assert cli.main(["export", "dataset", str(built.experiment_id), "--out", str(tmp_path / "ds")]) == 2
    assert "pip install 'rbrl-studio[datasets]'" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
