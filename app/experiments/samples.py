"""An experiment's sample videos, shown to participants before they label: uploaded or taken from
a rendered clip, listed, and deleted (until the experiment starts)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session, defer

from app.errors import Conflict, Invalid, NotFound, nothing_on_refusal
from app.experiments.editable import edit_refusal
from app.experiments.uploads import video_problem
from app.models import Clip, Experiment, SampleVideo
from app.schemas import holds_nul


@nothing_on_refusal
def add_sample(
    session: Session, *, experiment: Experiment, video: bytes, desired: bool, caption: str
) -> SampleVideo:
    """Store an uploaded sample video (commits); Invalid unless it is an MP4 within the size limit."""
    refusal = edit_refusal(session, experiment)
    if refusal:
        raise Conflict(refusal)
    problem = video_problem(video)
    if problem:
        raise Invalid(problem)
    if holds_nul(caption):
        raise Invalid("the caption must not hold a NUL character (\\0), which cannot be stored")
    sample = SampleVideo(
        experiment_id=experiment.id, desired=desired, caption=caption.strip()[:500], video=video,
        mime_type="video/mp4",
    )
    session.add(sample)
    session.commit()
    return sample


@nothing_on_refusal
def add_sample_from_clip(
    session: Session, *, experiment: Experiment, clip_id: int, desired: bool, caption: str
) -> SampleVideo:
    """Use a clip the trainer rendered from a stored segment as a sample video (commits)."""
    clip = session.get(Clip, clip_id)
    if clip is None:
        raise NotFound(f"there is no clip {clip_id}")
    sample = add_sample(session, experiment=experiment, video=clip.video, desired=desired, caption=caption)
    sample.segment_id = clip.segment_id
    session.commit()
    return sample


def list_samples(session: Session, *, experiment: Experiment) -> list[SampleVideo]:
    return list(
        session.scalars(
            select(SampleVideo)
            .options(defer(SampleVideo.video))  # loaded when used (a clone); pages stream each by its URL
            .where(SampleVideo.experiment_id == experiment.id)
            .order_by(SampleVideo.desired.desc(), SampleVideo.id)
        )
    )


def get_sample(session: Session, *, experiment: Experiment, sample_id: int) -> SampleVideo:
    sample = session.get(SampleVideo, sample_id)
    if sample is None or sample.experiment_id != experiment.id:
        raise NotFound("no such sample video")
    return sample


@nothing_on_refusal
def delete_sample(session: Session, *, experiment: Experiment, sample_id: int) -> None:
    refusal = edit_refusal(session, experiment)
    if refusal:
        raise Conflict(refusal)
    session.delete(get_sample(session, experiment=experiment, sample_id=sample_id))
    session.commit()
