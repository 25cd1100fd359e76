"""Which code a self-enrolled participant's last page shows, and storing it when they reach it.

Apart from app.enrolment.service, which builds on the participant's flow: the flow records the
code when a participant enters the last stage (app.participants.flow.enter_stage), so this
module must not import the flow.
"""

from __future__ import annotations

from typing import Literal

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import EnrolmentLink, Participant
from app.raters import attention

EndingKind = Literal["completion", "declined", "failed_checks", "full"]


def ending(link: EnrolmentLink, *, declined: bool, full: bool, failed_checks: bool) -> tuple[EndingKind, str]:
    """Which ending a participant's last page shows, and its code (empty: none set). The one rule
    for the page and the export's `code_kind` and `code_shown`."""
    if full:
        return "full", link.full_code or link.declined_code  # none set: as if they had not taken part
    if declined:
        return "declined", link.declined_code
    if failed_checks:
        return "failed_checks", link.failed_check_code or link.completion_code  # none set: checks are only reported
    return "completion", link.completion_code


def link_of(session: Session, experiment_id: int) -> EnrolmentLink | None:
    return session.scalar(select(EnrolmentLink).where(EnrolmentLink.experiment_id == experiment_id))


def current_ending(session: Session, *, participant: Participant, link: EnrolmentLink) -> tuple[EndingKind, str]:
    """The ending the link's settings give this participant now (attention checks as they stand)."""
    declined = participant.declined_at is not None
    full = participant.turned_away_at is not None
    failed = not declined and not full and attention.result_for(session, participant=participant).failed
    return ending(link, declined=declined, full=full, failed_checks=failed)


def record_ending(session: Session, *, participant: Participant) -> None:
    """Store the code the participant's last page shows them, as the link's settings give it at the
    moment they reach that page (no commit: the caller's move to that page commits it). Once
    stored it stays: what they were shown is history. Nothing for who was added by hand."""
    if participant.code_kind is not None or participant.external_id is None:
        return
    link = link_of(session, participant.experiment_id)
    if link is None:
        return
    participant.code_kind, participant.code_shown = current_ending(session, participant=participant, link=link)
