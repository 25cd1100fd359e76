"""Checkpoints any worker can reach: stored, pruned, unpacked elsewhere, and refused when damaged."""

from __future__ import annotations

import io
import threading
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.models import Checkpoint, CheckpointChunk, CheckpointStore, Run, RunStatus, utcnow
from tests.conftest import Study
from trainer import checkpoints, store
from trainer.checkpoints import CheckpointOptions, CheckpointUnavailable
from trainer.worker import work

DATABASE = CheckpointOptions(store=CheckpointStore.database, keep=2)
DIRECTORY = CheckpointOptions(store=CheckpointStore.directory, keep=2)


def write_folder(checkpoint_dir: Path, version: int, *, seed: int) -> Path:
    """A checkpoint folder as the worker writes it; the pool is the big file (as in real runs)."""
    folder = checkpoints.version_dir(checkpoint_dir, version)
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for name in checkpoints.FILES_NEEDED:
        size = 9 * 1024 * 1024 if name == "pool.npz" else 1000
        (folder / name).write_bytes(rng.bytes(size))
    return folder


def hold(session_factory: sessionmaker[Session], run_id: int, worker_id: str = "a") -> None:
    """Make `worker_id` the run's worker, as a claim does (only it may checkpoint the run)."""
    with session_factory() as session:
        session.execute(update(Run).where(Run.id == run_id).values(
            status=RunStatus.running.value, worker_id=worker_id, lease_expires_at=utcnow() + timedelta(seconds=60)))
        session.commit()


def save(session_factory: sessionmaker[Session], run_id: int, checkpoint_dir: Path, version: int,
         options: CheckpointOptions = DATABASE) -> Checkpoint:
    hold(session_factory, run_id)
    folder = write_folder(checkpoint_dir, version, seed=version)
    with session_factory() as session:
        return checkpoints.save(
            session, options=options, run_id=run_id, worker_id="a", version=version, directory=folder,
            env_steps=1000 * version, label_ids=list(range(version)),
        )


def latest(session_factory: sessionmaker[Session], run_id: int) -> Checkpoint:
    with session_factory() as session:
        row = store.latest_checkpoint(session, run_id=run_id)
        assert row is not None
        session.expunge(row)
        return row


def unpack(session_factory: sessionmaker[Session], checkpoint: Checkpoint, checkpoint_dir: Path) -> Path:
    with session_factory() as session:
        return checkpoints.unpack(session, checkpoint, checkpoint_dir=checkpoint_dir)


def test_a_checkpoint_saved_on_one_host_unpacks_on_another(
    session_factory: sessionmaker[Session], study: Study, tmp_path: Path
) -> None:
    host_a, host_b = tmp_path / "a" / "run", tmp_path / "b" / "run"
    save(session_factory, study.run_id, host_a, 1)
    row = latest(session_factory, study.run_id)
    assert row.store == "database" and row.path is None and row.size_bytes and row.size_bytes > 9 * 1024 * 1024
    with session_factory() as session:
        chunks = session.scalars(select(CheckpointChunk.seq).where(CheckpointChunk.checkpoint_id == row.id)).all()
    assert sorted(chunks) == [0, 1, 2]  # 9 MB in 4 MB pieces

    folder = unpack(session_factory, row, host_b)
    assert folder.parent == host_b and not (tmp_path / "b" / "other").exists()
    for name in checkpoints.FILES_NEEDED:
        assert (folder / name).read_bytes() == (host_a / "v00001" / name).read_bytes(), name
    # A second resume on the same host unpacks afresh over its cache.
    (folder / "ppo.zip").write_bytes(b"stale")
    assert (unpack(session_factory, row, host_b) / "ppo.zip").read_bytes() == (host_a / "v00001" / "ppo.zip").read_bytes()


def test_only_the_newest_versions_keep_their_bytes(
    session_factory: sessionmaker[Session], study: Study, tmp_path: Path
) -> None:
    cache = tmp_path / "a" / "run"
    for version in range(1, 6):
        save(session_factory, study.run_id, cache, version)
    with session_factory() as session:
        rows = session.scalars(select(Checkpoint).where(Checkpoint.run_id == study.run_id).order_by(Checkpoint.version)).all()
        with_bytes = set(session.scalars(select(CheckpointChunk.checkpoint_id).distinct()).all())
        for row in rows:
            session.expunge(row)
    assert [r.version for r in rows] == [1, 2, 3, 4, 5]
    assert [r.pruned_at is not None for r in rows] == [True, True, True, False, False]
    assert with_bytes == {rows[3].id, rows[4].id}
    # Pruned rows keep what they say about the run.
    assert [(r.env_steps, r.n_labels, r.label_ids) for r in rows[:2]] == [(1000, 1, [0]), (2000, 2, [0, 1])]
    # The saving worker's cache holds the newest version only.
    assert sorted(p.name for p in cache.iterdir() if p.is_dir()) == ["v00005"]
    with pytest.raises(CheckpointUnavailable, match=rf"checkpoint v1 of run {study.run_id} .*pruned"):
        unpack(session_factory, rows[0], tmp_path / "b")


def test_corrupt_or_missing_bytes_are_refused_with_the_checkpoints_name(
    session_factory: sessionmaker[Session], study: Study, tmp_path: Path
) -> None:
    save(session_factory, study.run_id, tmp_path / "a", 1)
    row = latest(session_factory, study.run_id)
    with session_factory() as session:
        session.execute(
            update(CheckpointChunk)
            .where(CheckpointChunk.checkpoint_id == row.id, CheckpointChunk.seq == 1)
            .values(data=b"\0" * 4 * 1024 * 1024)
        )
        session.commit()
    host_b = tmp_path / "b"
    with pytest.raises(CheckpointUnavailable, match=rf"checkpoint v1 of run {study.run_id} \(database store\) is corrupt"):
        unpack(session_factory, row, host_b)
    assert not checkpoints.version_dir(host_b, 1).exists()  # nothing half-unpacked to load by mistake

    with session_factory() as session:
        session.execute(CheckpointChunk.__table__.delete().where(CheckpointChunk.checkpoint_id == row.id))
        session.commit()
    with pytest.raises(CheckpointUnavailable, match=rf"checkpoint v1 of run {study.run_id} .*missing from the database"):
        unpack(session_factory, row, host_b)

    # Intact bytes that are no checkpoint archive (written by something else) are refused too.
    with session_factory() as session:
        store.add_checkpoint(session, run_id=study.run_id, worker_id="a", version=2, env_steps=2000, label_ids=[],
                             packed=io.BytesIO(b"not a tar archive" * 100))
    with pytest.raises(CheckpointUnavailable, match=rf"checkpoint v2 of run {study.run_id} .*cannot be unpacked"):
        unpack(session_factory, latest(session_factory, study.run_id), host_b)


def test_a_directory_checkpoint_resumes_on_its_own_host_only(
    session_factory: sessionmaker[Session], study: Study, tmp_path: Path
) -> None:
    host_a = tmp_path / "a"
    for version in (1, 2, 3):
        save(session_factory, study.run_id, host_a, version, options=DIRECTORY)
    row = latest(session_factory, study.run_id)
    assert row.store == "directory" and row.path == str(checkpoints.version_dir(host_a, 3))
    assert unpack(session_factory, row, tmp_path / "ignored") == checkpoints.version_dir(host_a, 3)
    assert not checkpoints.version_dir(host_a, 1).exists()  # pruned: its folder went with its bytes
    assert checkpoints.version_dir(host_a, 2).exists()

    # A worker on another host does not see host a's DATA_DIR.
    checkpoints.version_dir(host_a, 3).rename(tmp_path / "elsewhere")
    with pytest.raises(CheckpointUnavailable, match=r"checkpoint v3 .*not on this host; CHECKPOINT_STORE=database"):
        unpack(session_factory, row, tmp_path / "b")


def test_a_run_whose_newest_checkpoint_is_corrupt_fails_naming_it(
    session_factory: sessionmaker[Session], study: Study, tmp_path: Path
) -> None:
    save(session_factory, study.run_id, tmp_path / "a" / "checkpoints" / f"run-{study.run_id}", 1)
    row = latest(session_factory, study.run_id)
    with session_factory() as session:
        session.execute(update(CheckpointChunk).where(CheckpointChunk.checkpoint_id == row.id, CheckpointChunk.seq == 0)
                        .values(data=b"not a checkpoint"))
        session.commit()
        store.release_run(session, run_id=study.run_id, worker_id="a", env_steps=1000)  # a stopped
    ended = work(session_factory=session_factory, data_dir=tmp_path / "b", stop=threading.Event(), worker_id="b",
                 poll_s=0.05, max_runs=1, checkpoint_options=DATABASE)
    assert ended == 1
    with session_factory() as session:
        run = session.get(Run, study.run_id)
        assert run is not None
        assert run.status == "failed"
        assert f"checkpoint v1 of run {study.run_id} (database store) is corrupt" in (run.error or "")
        # The damaged row and its bytes stay for a person to look at; nothing was added.
        assert session.scalars(select(Checkpoint.version).where(Checkpoint.run_id == study.run_id)).all() == [1]
    with session_factory() as session:
        assert store.claim_run(session, worker_id="c", lease_s=60) is None  # a failed run is not retried


def test_a_worker_whose_lease_ran_out_records_no_checkpoint_once_another_took_the_run(
    session_factory: sessionmaker[Session], study: Study, tmp_path: Path
) -> None:
    save(session_factory, study.run_id, tmp_path / "a", 1)
    with session_factory() as session:
        later = utcnow() + timedelta(seconds=61)
        assert store.claim_run(session, worker_id="b", lease_s=60, now=later) is not None
    # a has not noticed yet: it goes on from its own count, the very version b counts to next.
    folder = write_folder(tmp_path / "a", 2, seed=2)
    with session_factory() as session, pytest.raises(store.LeaseLost, match="no longer held by worker a"):
        checkpoints.save(session, options=DATABASE, run_id=study.run_id, worker_id="a", version=2,
                         directory=folder, env_steps=2000, label_ids=[0, 1])
    assert latest(session_factory, study.run_id).version == 1
    assert folder.exists()  # a's own cache; nothing of it reached the database
    # The run's owner saves its next version as if a had never tried.
    with session_factory() as session:
        row = checkpoints.save(session, options=DATABASE, run_id=study.run_id, worker_id="b", version=2,
                               directory=write_folder(tmp_path / "b", 2, seed=3), env_steps=1500, label_ids=[0])
        assert (row.version, row.env_steps) == (2, 1500)
