"""Archiving an experiment while participants are in a timed condition (issue #27): their page
would close ("This study is closed", no code) while their paid time ran out unseen. Archiving is
refused then, saying how many and what to do, and nothing changes; archiving anyway is asked for
in so many words, and ends those conditions now, flagged `archived` (sessions.csv, the dashboard),
their active time as far as the clips were on offer. Who is not in a timed condition (not started,
finished, time up, untimed) does not stop an archive. Every test runs on SQLite and on PostgreSQL."""

from __future__ import annotations

import csv
import io
import re
from datetime import datetime, timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app.errors import Conflict
from app.experiments import service as experiments
from app.export import tables
from app.models import Assignment, Experiment, Participant, Run, utcnow
from app.participants import labelling
from app.schemas import LabelIn
from app.vocabulary import EarlyEnd
from tests.app.conftest import TIMED_MINUTES, enter_condition, page_csrf, timed_study
from tests.conftest import add_rating_queries

def _mid_study(session: Session, real_segment, real_clip, t0: datetime):  # type: ignore[no-untyped-def]
    """Four participants: `labelling` labels with a clip on offer from t0 (one label at t0 + 1 minute);
    `standing` has waited for clips since t0 (their clock stands still: still in their condition,
    whether they are still there or left the tab open and went); `over` entered at t0 - TIMED_MINUTES (time
    up); `fresh` has not started."""
    experiment, (labelling_, standing, over, fresh) = timed_study(session, n=4)
    add_rating_queries(session, run_id=labelling_.assignments[0].run_id, segment=real_segment, clip=real_clip, n=2)
    enter_condition(session, labelling_, t0)
    (query, *_) = labelling.next_queries(session, participant=labelling_, now=t0).queries
    labelling.submit_label(session, participant=labelling_, now=t0 + timedelta(minutes=1),
                           data=LabelIn(id=f"label-{query.id:06d}", query_id=query.id, rating=1))  # fmt: skip
    enter_condition(session, standing, t0)
    add_rating_queries(session, run_id=over.assignments[0].run_id, segment=real_segment, clip=real_clip, n=1)
    enter_condition(session, over, t0 - timedelta(minutes=TIMED_MINUTES + 1))
    labelling.next_queries(session, participant=over, now=t0 - timedelta(minutes=TIMED_MINUTES + 1))
    return experiment, labelling_, standing, over, fresh


def _snapshot(session: Session, experiment_id: int) -> tuple:
    session.expire_all()
    experiment = session.get(Experiment, experiment_id)
    assert experiment is not None
    assignments = session.query(Assignment).join(Participant).filter(Participant.experiment_id == experiment_id)
    runs = session.query(Run).filter(Run.experiment_id == experiment_id)
    return (
        experiment.archived,
        sorted((a.id, a.ends_at, a.paused_since, a.paused_s, a.ended_early, a.finished_at) for a in assignments),
        sorted((r.id, r.status, r.paused_by, r.requested) for r in runs),
    )


def test_archiving_is_refused_while_participants_are_in_a_timed_condition_and_nothing_changes(
    session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    t0 = utcnow() - timedelta(minutes=3)
    with session_factory() as session:
        experiment, *_ = _mid_study(session, real_segment, real_clip, t0)
        before = _snapshot(session, experiment.id)
        with pytest.raises(Conflict) as refused:
            experiments.set_archived(session, experiment=experiment, archived=True)
        message = refused.value.message
        # Two of the four are in their condition now, the one whose clock stands still included.
        assert message.startswith("2 participants are in a timed condition now"), message
        assert "archive anyway" in message.lower() and "ended_early" in message
        assert _snapshot(session, experiment.id) == before


def test_archiving_anyway_ends_their_conditions_now_flagged_archived(
    session_factory: sessionmaker[Session], researcher_client: TestClient, real_segment, real_clip
) -> None:
    t0 = utcnow() - timedelta(minutes=3)
    with session_factory() as session:
        experiment, labelling_, standing, over, fresh = _mid_study(session, real_segment, real_clip, t0)
        now = utcnow()
        experiments.set_archived(session, experiment=experiment, archived=True, end_conditions=True, now=now)
        session.expire_all()
        assert session.get(Experiment, experiment.id).archived  # type: ignore[union-attr]
        cut = {p.code: p.assignments[0] for p in (labelling_, standing)}
        for assignment in cut.values():
            assert (assignment.ended_early, assignment.ends_at, assignment.paused_since) == (
                EarlyEnd.archived.value, now, None
            )
        # The one who waited: their wait is counted as a pause, so their active time is nil.
        assert cut[standing.code].paused_s == pytest.approx((now - t0).total_seconds())
        # Who was not in a timed condition is left as they were.
        assert over.assignments[0].ended_early is None and fresh.assignments[0].started_at is None
        rows = {r["participant_code"]: r for r in csv.DictReader(io.StringIO(
            b"".join(tables.iter_csv(session, experiment_id=experiment.id, table="sessions")).decode().lstrip("\ufeff")
        ))}  # fmt: skip
        assert rows[labelling_.code]["condition_1_ended_early"] == "archived"
        active = float(rows[labelling_.code]["condition_1_active_minutes"])
        assert active == pytest.approx((now - t0).total_seconds() / 60, abs=0.06)
        assert float(rows[standing.code]["condition_1_active_minutes"]) == 0.0
        assert rows[over.code]["condition_1_ended_early"] == ""
        experiment_id, code = experiment.id, labelling_.code
    html = researcher_client.get(f"/experiments/{experiment_id}/dashboard").text
    (row,) = [r for r in re.findall(r"<tr>.*?</tr>", html, flags=re.S) if f"<code>{code}</code>" in r]
    assert f"cut short: {EarlyEnd.archived.description}" in row

    # Unarchived, they find their condition over and move on.
    with session_factory() as session:
        experiments.set_archived(session, experiment=session.get(Experiment, experiment_id), archived=False)  # type: ignore[arg-type]
        participant = labelling.get_participant(session, token=labelling_.token)
        with pytest.raises(Conflict, match="time is up"):
            labelling.next_queries(session, participant=participant, now=utcnow())


def test_the_archive_button_says_why_it_refuses_and_archives_anyway_when_asked(
    session_factory: sessionmaker[Session], researcher_client: TestClient, real_segment, real_clip
) -> None:
    with session_factory() as session:
        experiment, *_ = _mid_study(session, real_segment, real_clip, utcnow() - timedelta(minutes=3))
        experiment_id = experiment.id
        before = _snapshot(session, experiment_id)
    page = f"/experiments/{experiment_id}"
    csrf = page_csrf(researcher_client, page)
    refused = researcher_client.post(f"{page}/archive", data={"csrf_token": csrf}, follow_redirects=False)
    assert refused.status_code == 409
    assert "2 participants are in a timed condition now" in refused.text
    assert 'name="end_conditions" value="1"' in refused.text  # the button that archives anyway
    with session_factory() as session:
        assert _snapshot(session, experiment_id) == before
    anyway = researcher_client.post(f"{page}/archive", data={"csrf_token": csrf, "end_conditions": "1"},
                                    follow_redirects=False)  # fmt: skip
    assert anyway.status_code == 303 and anyway.headers["location"] == f"{page}?notice=archived"
    with session_factory() as session:
        assert session.get(Experiment, experiment_id).archived  # type: ignore[union-attr]
        ended = session.query(Assignment).filter(Assignment.ended_early == EarlyEnd.archived.value).count()
        assert ended == 2
    # Nobody in a timed condition: archiving is what it was, one press.
    with session_factory() as session:
        empty, _ = timed_study(session, n=1)
        empty_id = empty.id
    done = researcher_client.post(f"/experiments/{empty_id}/archive", data={"csrf_token": csrf}, follow_redirects=False)
    assert done.status_code == 303
