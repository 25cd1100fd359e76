"""The trainer's side of the database: claim runs, write segments/clips/queries, read labels."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import BinaryIO

import numpy as np
from sqlalchemy import delete, func, or_, select, update
from sqlalchemy.orm import Session, aliased

from app.arrays import array_from_bytes, array_to_bytes
from app.models import (
    Checkpoint,
    CheckpointChunk,
    CheckpointStore,
    Clip,
    Experiment,
    Label,
    Metric,
    Query,
    QueryStatus,
    Run,
    RunStatus,
    Segment,
    utcnow,
)
from app.participants import capacity
from app.participants.capacity import NEED_LATER, NEED_NEXT, NEED_NOW, NO_NEED, RunNeed, run_needs
from app.raters.repeats import trains_on_repeats
from app.runs import service as runs
from app.vocabulary import RATING, trainable
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData


def _claimable(now: datetime, dead: list[str]):  # type: ignore[no-untyped-def]
    """SQL: a run somebody wants (app.runs.service.wanted), queued, or running on a worker that is
    dead or whose lease expired, with no pause or stop asked of it."""
    orphan = runs.orphaned(now, dead) & Run.requested.is_(None)
    return runs.wanted() & or_(Run.status == RunStatus.queued.value, orphan)


def _by_need(run_ids: list[int], needs: dict[int, RunNeed], begun: set[int]) -> list[int]:
    """Runs in claim order (app.participants.capacity): people labelling it now, then a participant's
    next condition, then later ones, each by arrival, a participant's begun runs (a dead worker's,
    one given back) before the rest; runs nobody needs last, by id."""

    def key(run_id: int) -> tuple[int, int, bool, int]:
        need, participant, _ = needs[run_id].key if run_id in needs else (NO_NEED, 0, run_id)
        return (need, participant, run_id not in begun, run_id)

    return sorted(run_ids, key=key)


def claim_run(session: Session, *, worker_id: str, lease_s: float, now: datetime | None = None) -> Run | None:
    """Atomically take a queued run, or a running one whose worker is dead or lease expired.

    A dead worker's runs are first queued again (app.runs.service.release_orphans): within
    capacity.MISSED_BEATS heartbeats of its last, not at its lease's end. The run people need
    soonest comes first (app.participants.capacity.run_needs): a participant's second
    condition must not take the worker while another participant waits for clips of their
    current one. The conditional UPDATE is the lock: of two workers racing for one run, one
    updates a row and the other updates none and tries the next candidate.
    """
    now = now or utcnow()
    dead = runs.dead_workers(session, now=now)
    runs.release_orphans(session, now=now, dead=dead)
    claimable = _claimable(now, dead)
    candidates = session.execute(select(Run.id, Run.started_at).where(claimable)).all()
    if not candidates:
        session.commit()
        return None
    begun = {run_id for run_id, started in candidates if started is not None}
    for run_id in _by_need([c[0] for c in candidates], run_needs(session, now=now), begun):
        result = session.execute(
            update(Run)
            .where(Run.id == run_id, claimable)
            .values(
                status=RunStatus.running.value,
                worker_id=worker_id,
                lease_expires_at=now + timedelta(seconds=lease_s),
                started_at=func.coalesce(Run.started_at, now),
            )
            .execution_options(synchronize_session=False)
        )
        session.commit()
        if result.rowcount == 1:
            return session.get(Run, run_id, populate_existing=True)
    return None


def ahead_of_people(session: Session, *, run_id: int, now: datetime | None = None) -> bool:
    """True while somebody who has started the study will label this run later and nobody labels
    it now (app.participants.capacity's need "next" or "later")."""
    need = run_needs(session, now=now or utcnow()).get(run_id)
    return need is not None and need.need in (NEED_NEXT, NEED_LATER)


def clips_needed(session: Session, *, run_id: int, now: datetime | None = None) -> RunNeed | None:
    """How soon a participant still needs this run's clips (app.participants.capacity.clips_needed,
    the one rule), or None: nobody will label it again. A run past its steps is kept while not None."""
    return capacity.clips_needed(session, run_id=run_id, now=now or utcnow())


def should_yield(session: Session, *, run_id: int, now: datetime | None = None) -> bool:
    """True when a run waiting for a worker is needed sooner than this one (the claim order).

    The worker then checkpoints and releases its run (it resumes later) and takes the other:
    with fewer workers than runs, people's time goes first. Runs needed equally soon never
    yield to each other, so two of them cannot take turns at the worker without end.
    """
    now = now or utcnow()
    needs = run_needs(session, now=now)
    mine = needs[run_id].need if run_id in needs else NO_NEED
    if mine == NEED_NOW:
        return False
    waiting = session.scalars(
        select(Run.id).where(_claimable(now, runs.dead_workers(session, now=now)), Run.id != run_id)
    )
    return any(other in needs and needs[other].need < mine for other in waiting)


def renew_lease(session: Session, *, run_id: int, worker_id: str, lease_s: float, env_steps: int) -> bool:
    """Extend this worker's lease and record progress; False if the run is no longer ours."""
    result = session.execute(
        update(Run)
        .where(Run.id == run_id, Run.worker_id == worker_id, Run.status == RunStatus.running.value)
        .values(lease_expires_at=utcnow() + timedelta(seconds=lease_s), env_steps=env_steps)
    )
    session.commit()
    return result.rowcount == 1


def set_total_steps(session: Session, *, run_id: int, total_steps: int) -> None:
    """The steps a run is to make in all: a dataset run's are its segments' steps (trainer.dataset_run)."""
    session.execute(update(Run).where(Run.id == run_id).values(total_steps=total_steps))
    session.commit()


def finish_run(
    session: Session,
    *,
    run_id: int,
    worker_id: str,
    status: RunStatus,
    env_steps: int | None = None,
    error: str | None = None,
) -> None:
    values = dict(status=status.value, finished_at=utcnow(), lease_expires_at=None, error=error, requested=None)
    if env_steps is not None:
        values["env_steps"] = env_steps
    session.execute(update(Run).where(Run.id == run_id, Run.worker_id == worker_id).values(**values))
    session.commit()


def release_run(session: Session, *, run_id: int, worker_id: str, env_steps: int) -> RunStatus | None:
    """Give a run back (the worker stops, yields, or lets it go as asked): queued for another
    worker, or paused or stopped if a researcher asked (app.runs.service). Returns the status
    it now has; None if the run was no longer this worker's."""
    # One UPDATE reads the request it honours: one made meanwhile cannot be lost.
    result = session.execute(
        update(Run)
        .where(Run.id == run_id, Run.worker_id == worker_id, Run.status == RunStatus.running.value)
        .values(**runs.let_go_values(utcnow()), env_steps=env_steps)
        .execution_options(synchronize_session=False)
    )
    session.commit()
    if result.rowcount != 1:
        return None
    return RunStatus(session.scalar(select(Run.status).where(Run.id == run_id)))


def let_go_reason(session: Session, *, run_id: int) -> str | None:
    """Why this run's worker should checkpoint and let it go now (app.runs.service), or None."""
    return runs.let_go_reason(session, run_id=run_id)


def pending_query_count(session: Session, *, run_id: int) -> int:
    return session.scalar(
        select(func.count(Query.id)).where(Query.run_id == run_id, Query.status == QueryStatus.pending.value)
    ) or 0


def source_dataset(session: Session, *, run_id: int) -> str | None:
    """The Minari dataset the run's experiment takes its clips from (trainer.dataset_run), or None."""
    return session.scalar(
        select(Experiment.source_dataset).join(Run, Run.experiment_id == Experiment.id).where(Run.id == run_id)
    )


def query_segment_steps(session: Session, *, run_id: int) -> set[int]:
    """The `env_step`s of the segments the run has asked about: which of a dataset's it has taken."""
    return set(session.scalars(select(Segment.env_step).where(Segment.run_id == run_id, Segment.purpose == "query")))


def save_segment(session: Session, *, run_id: int, segment: SegmentData, purpose: str = "query") -> Segment:
    row = Segment(
        run_id=run_id,
        purpose=purpose,
        env_step=segment.env_step,
        n_steps=segment.n_steps,
        observations=array_to_bytes(segment.observations),
        actions=array_to_bytes(segment.actions),
        qpos=array_to_bytes(segment.qpos),
        qvel=array_to_bytes(segment.qvel),
        true_return=segment.true_return,
    )
    session.add(row)
    session.flush()
    return row


def save_clip(session: Session, *, segment_id: int, clip: EncodedClip) -> Clip:
    row = Clip(
        segment_id=segment_id,
        video=clip.video,
        mime_type=clip.mime_type,
        fps=clip.fps,
        n_frames=clip.n_frames,
        width=clip.width,
        height=clip.height,
    )
    session.add(row)
    session.flush()
    return row


def enqueue_query(
    session: Session, *, run_id: int, kind: str, clip_a_id: int, clip_b_id: int | None = None, score: float | None
) -> Query:
    query = Query(
        run_id=run_id, kind=kind, clip_a_id=clip_a_id, clip_b_id=clip_b_id, score=score,
        status=QueryStatus.pending.value,
    )
    session.add(query)
    session.flush()
    return query


@dataclass(frozen=True)
class RatingLabels:
    """All trainable ratings of a run. observations (B, k, obs_dim), actions (B, k, act_dim), ratings (B,)."""

    label_ids: list[int]
    observations: np.ndarray
    actions: np.ndarray
    ratings: np.ndarray


@dataclass(frozen=True)
class PreferenceLabels:
    """All trainable preferences of a run: pairs (a, b) of segments, each (B, k, dim);
    preferences (B,) in {0, 0.5, 1}, 1 meaning b is better."""

    label_ids: list[int]
    observations_a: np.ndarray
    actions_a: np.ndarray
    observations_b: np.ndarray
    actions_b: np.ndarray
    preferences: np.ndarray


def _trainable(run_id: int):  # type: ignore[no-untyped-def]
    """This run's labels that train (app.vocabulary.trainable); answers to re-shown clips only if
    the experiment says so (app.raters.repeats.trains_on_repeats)."""
    return (Label.run_id == run_id, *trainable(), trains_on_repeats(run_id))


def trainable_label_stats(session: Session, *, run_id: int) -> tuple[int, datetime | None]:
    """How many labels would train now, and when the newest of them was given."""
    count, newest = session.execute(
        select(func.count(Label.id), func.max(Label.answered_at)).where(*_trainable(run_id))
    ).one()
    return int(count or 0), newest


def trainable_label_ids(session: Session, *, run_id: int, kind: str) -> list[int]:
    """The ids `load_labels` would return, without loading any segment."""
    value = Label.rating if kind == RATING else Label.preference
    return list(
        session.scalars(select(Label.id).where(*_trainable(run_id), value.is_not(None)).order_by(Label.id))
    )


def load_rating_labels(session: Session, *, run_id: int) -> RatingLabels:
    clip = aliased(Clip)
    rows = session.execute(
        select(Label.id, Label.rating, Segment.observations, Segment.actions)
        .join(Query, Query.id == Label.query_id)
        .join(clip, clip.id == Query.clip_a_id)
        .join(Segment, Segment.id == clip.segment_id)
        .where(*_trainable(run_id), Label.rating.is_not(None))
        .order_by(Label.id)
    ).all()
    return RatingLabels(
        label_ids=[r[0] for r in rows],
        observations=_stack([r[2] for r in rows]),
        actions=_stack([r[3] for r in rows]),
        ratings=np.array([r[1] for r in rows], dtype=np.int64),
    )


def load_preference_labels(session: Session, *, run_id: int) -> PreferenceLabels:
    clip_a, clip_b = aliased(Clip), aliased(Clip)
    seg_a, seg_b = aliased(Segment), aliased(Segment)
    rows = session.execute(
        select(Label.id, Label.preference, seg_a.observations, seg_a.actions, seg_b.observations, seg_b.actions)
        .join(Query, Query.id == Label.query_id)
        .join(clip_a, clip_a.id == Query.clip_a_id)
        .join(seg_a, seg_a.id == clip_a.segment_id)
        .join(clip_b, clip_b.id == Query.clip_b_id)
        .join(seg_b, seg_b.id == clip_b.segment_id)
        .where(*_trainable(run_id), Label.preference.is_not(None))
        .order_by(Label.id)
    ).all()
    return PreferenceLabels(
        label_ids=[r[0] for r in rows],
        observations_a=_stack([r[2] for r in rows]),
        actions_a=_stack([r[3] for r in rows]),
        observations_b=_stack([r[4] for r in rows]),
        actions_b=_stack([r[5] for r in rows]),
        preferences=np.array([r[1] for r in rows], dtype=np.float32),
    )


def load_labels(session: Session, *, run_id: int, kind: str) -> RatingLabels | PreferenceLabels:
    if kind == RATING:
        return load_rating_labels(session, run_id=run_id)
    return load_preference_labels(session, run_id=run_id)


def _stack(blobs: list[bytes]) -> np.ndarray:
    return np.stack([array_from_bytes(b) for b in blobs]) if blobs else np.zeros((0,), dtype=np.float32)


def log_metrics(session: Session, *, run_id: int, step: int, values: dict[str, float]) -> None:
    session.add_all(Metric(run_id=run_id, step=step, name=k, value=float(v)) for k, v in values.items())
    session.commit()


def latest_checkpoint(session: Session, *, run_id: int) -> Checkpoint | None:
    return session.scalar(
        select(Checkpoint).where(Checkpoint.run_id == run_id).order_by(Checkpoint.version.desc()).limit(1)
    )


CHECKPOINT_CHUNK_BYTES = 4 * 1024 * 1024
"""Bytes per checkpoint_chunk row: small enough to write and read one at a time on any backend."""


class LeaseLost(RuntimeError):
    """The run is no longer this worker's: another worker took it after its lease expired."""


def add_checkpoint(
    session: Session,
    *,
    run_id: int,
    worker_id: str,
    version: int,
    env_steps: int,
    label_ids: list[int],
    path: str | None = None,
    packed: BinaryIO | None = None,
) -> Checkpoint:
    """Record a checkpoint: a folder `path` (directory store) or the bytes read from `packed`
    (database store, written in chunks with their size and SHA-256); one transaction.

    Only the worker holding the run may: otherwise this raises `LeaseLost` and writes nothing.
    A worker whose lease ran out keeps saving versions from its own count, which the run's new
    worker (resumed from the newest version) also counts up from; without this the two collide
    on a version, and the new worker, the run's owner, is the one whose save fails.
    """
    if (path is None) == (packed is None):
        raise ValueError("a checkpoint is either a path or packed bytes")
    # The transaction's first write: it takes the run's row (PostgreSQL) or the database
    # (SQLite), so no claim by another worker can fall between this check and the commit.
    held = session.execute(
        update(Run)
        .where(Run.id == run_id, Run.worker_id == worker_id, Run.status == RunStatus.running.value)
        .values(worker_id=worker_id)
    )
    if held.rowcount != 1:
        session.rollback()
        raise LeaseLost(f"run {run_id} is no longer held by worker {worker_id}: checkpoint v{version} not saved")
    row = Checkpoint(
        run_id=run_id, version=version, env_steps=env_steps, n_labels=len(label_ids), label_ids=label_ids,
        store=(CheckpointStore.directory if packed is None else CheckpointStore.database).value, path=path,
    )
    session.add(row)
    session.flush()
    if packed is not None:
        digest, size, seq = hashlib.sha256(), 0, 0
        while data := packed.read(CHECKPOINT_CHUNK_BYTES):
            chunk = CheckpointChunk(checkpoint_id=row.id, seq=seq, data=data)
            session.add(chunk)
            session.flush()
            session.expunge(chunk)  # keep one chunk in memory at a time
            digest.update(data)
            size += len(data)
            seq += 1
        row.sha256, row.size_bytes = digest.hexdigest(), size
    session.commit()
    return row


def checkpoint_chunks(session: Session, *, checkpoint_id: int) -> Iterator[bytes]:
    """A database-stored checkpoint's bytes, chunk by chunk in order (one in memory at a time)."""
    ids = session.scalars(
        select(CheckpointChunk.id).where(CheckpointChunk.checkpoint_id == checkpoint_id).order_by(CheckpointChunk.seq)
    ).all()
    for chunk_id in ids:
        data = session.scalar(select(CheckpointChunk.data).where(CheckpointChunk.id == chunk_id))
        if data is not None:
            yield data


def prune_checkpoints(session: Session, *, run_id: int, keep: int) -> list[Checkpoint]:
    """Drop the bytes of all but the run's newest `keep` intact checkpoints; their rows stay
    (steps, labels) and get `pruned_at`. Returns the rows pruned now; commits."""
    if keep < 1:
        raise ValueError("keep at least one checkpoint")
    old = list(session.scalars(
        select(Checkpoint)
        .where(Checkpoint.run_id == run_id, Checkpoint.pruned_at.is_(None))
        .order_by(Checkpoint.version.desc())
        .offset(keep)
    ))
    if old:
        session.execute(delete(CheckpointChunk).where(CheckpointChunk.checkpoint_id.in_([c.id for c in old])))
        now = utcnow()
        for row in old:
            row.pruned_at = now
    session.commit()
    return old
