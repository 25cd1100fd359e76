"""Where a run's checkpoints are kept, so that any worker can resume it (docs/scaling.md).

A checkpoint is a folder of files (the worker writes it, trainer/worker.py). With the database
store the folder is packed into one tar archive and kept in `checkpoint_chunk` rows, and the
folder under the worker's DATA_DIR is only a cache: a resuming worker, on any host, unpacks the
newest version there from the database. With the directory store the folder is the checkpoint,
so only a worker that sees the same DATA_DIR can resume. Either way only the newest
`keep` versions of a run keep their bytes; older rows keep their steps and labels.

A checkpoint whose bytes are missing, pruned or corrupt is never loaded: resuming raises
`CheckpointUnavailable` naming it, and the run fails with that message (an earlier version would
silently undo training that the run's metrics and queries already report).
"""

from __future__ import annotations

import hashlib
import shutil
import tarfile
import tempfile
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.orm import Session

from app.models import Checkpoint, CheckpointStore
from trainer import store

RUN_FILES = ("ppo.zip", "rng.json", "torch_rng.pt")
"""What every checkpoint folder holds (vecnormalize.pkl only when used)."""
FEEDBACK_FILES = ("reward_model.pt", "pool.npz")
"""...and a learned-reward run's (reward_scale.json only when used)."""
FILES_NEEDED = FEEDBACK_FILES + RUN_FILES


class CheckpointUnavailable(RuntimeError):
    """A run's checkpoint cannot be loaded: its bytes are gone, elsewhere or corrupt."""


@dataclass(frozen=True)
class CheckpointOptions:
    """Settings CHECKPOINT_STORE and CHECKPOINT_KEEP (app/settings.py)."""

    store: CheckpointStore = CheckpointStore.database
    keep: int = 3


def version_dir(checkpoint_dir: Path, version: int) -> Path:
    return checkpoint_dir / f"v{version:05d}"


def describe(checkpoint: Checkpoint) -> str:
    return f"checkpoint v{checkpoint.version} of run {checkpoint.run_id} ({checkpoint.store} store)"


def save(
    session: Session,
    *,
    options: CheckpointOptions,
    run_id: int,
    worker_id: str,
    version: int,
    directory: Path,
    env_steps: int,
    label_ids: list[int],
) -> Checkpoint:
    """Record the written folder `directory` as the run's checkpoint `version`, then prune.

    Raises `store.LeaseLost` (recording nothing) if `worker_id` no longer holds the run."""
    if options.store is CheckpointStore.database:
        with tempfile.TemporaryFile(dir=directory.parent) as packed:
            with tarfile.open(fileobj=packed, mode="w") as archive:
                for path in sorted(directory.iterdir()):
                    archive.add(path, arcname=path.name, recursive=False)
            packed.seek(0)
            row = store.add_checkpoint(
                session, run_id=run_id, worker_id=worker_id, version=version, env_steps=env_steps,
                label_ids=label_ids, packed=packed,
            )
        # The cache holds the newest version only: the database has the rest.
        for other in directory.parent.glob("v*"):
            if other != directory:
                shutil.rmtree(other, ignore_errors=True)
    else:
        row = store.add_checkpoint(
            session, run_id=run_id, worker_id=worker_id, version=version, env_steps=env_steps,
            label_ids=label_ids, path=str(directory),
        )
    for pruned in store.prune_checkpoints(session, run_id=run_id, keep=options.keep):
        if pruned.path:  # a folder on this host, if it was saved here
            shutil.rmtree(pruned.path, ignore_errors=True)
    return row


def unpack(
    session: Session, checkpoint: Checkpoint, *, checkpoint_dir: Path, needed: tuple[str, ...] = FILES_NEEDED
) -> Path:
    """The folder to resume `checkpoint` from: for the database store, freshly unpacked (and
    checked against its size and SHA-256) into `checkpoint_dir`, this worker's cache. It must
    hold the files `needed` (RUN_FILES for a run on the env's reward)."""
    name = describe(checkpoint)
    if checkpoint.pruned_at is not None:
        raise CheckpointUnavailable(f"{name}: its bytes were pruned")
    if checkpoint.store == CheckpointStore.directory.value:
        folder = Path(checkpoint.path or "")
        _check_files(folder, name, needed, hint=f"{folder} is not on this host; CHECKPOINT_STORE=database lets any host resume")
        return folder
    folder = version_dir(checkpoint_dir, checkpoint.version)
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(folder, ignore_errors=True)
    with tempfile.TemporaryFile(dir=checkpoint_dir) as packed:
        digest, size = hashlib.sha256(), 0
        for data in store.checkpoint_chunks(session, checkpoint_id=checkpoint.id):
            packed.write(data)
            digest.update(data)
            size += len(data)
        if size == 0:
            raise CheckpointUnavailable(f"{name}: its bytes are missing from the database")
        if size != checkpoint.size_bytes or digest.hexdigest() != checkpoint.sha256:
            raise CheckpointUnavailable(
                f"{name} is corrupt: {size} bytes with SHA-256 {digest.hexdigest()}, "
                f"saved as {checkpoint.size_bytes} bytes with SHA-256 {checkpoint.sha256}"
            )
        packed.seek(0)
        staging = Path(tempfile.mkdtemp(dir=checkpoint_dir, prefix=".unpack-"))
        try:
            try:
                with tarfile.open(fileobj=packed, mode="r") as archive:
                    archive.extractall(staging, filter="data")  # plain files only, inside `staging`
            except tarfile.TarError as exc:
                raise CheckpointUnavailable(f"{name} cannot be unpacked: {exc}") from exc
            staging.rename(folder)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    _check_files(folder, name, needed, hint="the archive lacks them")
    return folder


def _check_files(folder: Path, name: str, needed: tuple[str, ...], *, hint: str) -> None:
    missing = [f for f in needed if not (folder / f).is_file()]
    if missing:
        raise CheckpointUnavailable(f"{name}: {', '.join(missing)} missing in {folder} ({hint})")
