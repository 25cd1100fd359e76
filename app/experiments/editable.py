"""Whether an experiment may still be edited: not once its first participant has begun."""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.models import Experiment


def edit_refusal(session: Session, experiment: Experiment) -> str | None:
    """Why this experiment can no longer be edited at all, or None."""
    if experiment.started_at is not None:
        return (
            f"This experiment started on {experiment.started_at:%Y-%m-%d %H:%M} UTC, when its first participant "
            "began, and can no longer be edited: every participant must see the same study. Clone it to make a "
            "changed copy."
        )
    return None
