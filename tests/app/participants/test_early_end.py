"""A timed condition cut short says why (issue #27): its run done, failed or stopped with no clip left
for the participant, or the participant turned away. The cause is stored on the assignment and
shown in sessions.csv and on the dashboard, with the minutes clips were on offer; a condition
that ran its time has none. Migration 0009 adds the column and flags what ended early before it."""

from __future__ import annotations

import csv
import io
import re
from datetime import datetime, timedelta

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app.errors import Conflict
from app.export import tables
from app.migrate import alembic_config, upgrade
from app.models import EnrolmentLink, Participant, RunStatus, utcnow
from app.participants import labelling
from app.runs import service as runs
from app.schemas import LabelIn
from app.vocabulary import EarlyEnd
from tests.app.conftest import TIMED_MINUTES, enter_condition, timed_study
from tests.conftest import add_rating_queries
from trainer import store

def _label_one(session: Session, participant: Participant, *, served_at: datetime, answered_at: datetime) -> None:
    (query,) = labelling.next_queries(session, participant=participant, now=served_at).queries
    labelling.submit_label(session, participant=participant, now=answered_at,
                           data=LabelIn(id=f"label-{query.id:06d}", query_id=query.id, rating=1))  # fmt: skip


def _sessions(session: Session, experiment_id: int) -> dict[str, dict[str, str]]:
    text = b"".join(tables.iter_csv(session, experiment_id=experiment_id, table="sessions")).decode()
    return {row["participant_code"]: row for row in csv.DictReader(io.StringIO(text))}


def _dashboard_row(html: str, code: str) -> str:
    """The participant's row of the dashboard's table of conditions."""
    (row,) = [r for r in re.findall(r"<tr>.*?</tr>", html, flags=re.S) if f"<code>{code}</code>" in r]
    return row


def _end_run(session: Session, run_id: int, how: str) -> None:
    """The run ends as it does for real: its worker finishes it (done, failed), or a researcher stops
    it and its worker lets it go at the next rollout end."""
    run = store.claim_run(session, worker_id="w", lease_s=60)
    assert run is not None and run.id == run_id
    if how == "stopped":
        runs.stop(session, run=run)
        assert store.release_run(session, run_id=run_id, worker_id="w", env_steps=512) is RunStatus.stopped
    else:
        store.finish_run(session, run_id=run_id, worker_id="w", status=RunStatus(how), error="boom" if how == "failed" else None)
    session.expire_all()  # as the participant's next request, in a session of its own, reads it


@pytest.mark.parametrize(
    ("how", "cause"), [("done", EarlyEnd.run_done), ("failed", EarlyEnd.run_failed), ("stopped", EarlyEnd.run_stopped)]
)
def test_a_condition_whose_run_ended_is_cut_short_with_its_cause_in_the_database_sessions_csv_and_dashboard(
    session_factory: sessionmaker[Session], researcher_client: TestClient, real_segment, real_clip, how: str,
    cause: EarlyEnd,
) -> None:
    t0 = utcnow() - timedelta(minutes=2 * TIMED_MINUTES)
    with session_factory() as session:
        experiment, (cut, full) = timed_study(session, n=2)
        for participant in (cut, full):  # a clip on offer from the start: the clock runs at once
            add_rating_queries(session, run_id=participant.assignments[0].run_id, segment=real_segment,
                               clip=real_clip, n=1)  # fmt: skip
            enter_condition(session, participant, t0)
            _label_one(session, participant, served_at=t0, answered_at=t0 + timedelta(minutes=2))
        _end_run(session, cut.assignments[0].run_id, how)
        # Their page asks for the next clip at once: none is left and none will come.
        assert labelling.next_queries(session, participant=cut, now=t0 + timedelta(minutes=2)).queries == []
        with pytest.raises(Conflict, match="time is up"):
            labelling.next_queries(session, participant=cut, now=t0 + timedelta(minutes=3))
        session.expire_all()
        assert [p.assignments[0].ended_early for p in (cut, full)] == [cause.value, None]

        rows = _sessions(session, experiment.id)
        columns = ("condition_1_ended_early", "condition_1_active_minutes", "condition_1_labels_per_minute")
        # Cut short after 2 minutes with a clip on offer: 1 label in 2 minutes. The other ran its 10.
        assert tuple(rows[cut.code][c] for c in columns) == (cause.value, "2.0", "0.5")
        assert tuple(rows[full.code][c] for c in columns) == ("", "10.0", "0.1")

    html = researcher_client.get(f"/experiments/{experiment.id}/dashboard").text
    flagged = _dashboard_row(html, cut.code)
    assert f'<span class="warning" title="sessions.csv: ended_early = {cause.value}">cut short: {cause.description}</span>' in flagged
    assert "cut short" not in _dashboard_row(html, full.code)
    summary = researcher_client.get(f"/api/experiments/{experiment.id}/dashboard").json()
    assert {a["participant_code"]: a["ended_early"] for a in summary["assignments"]} == {cut.code: cause.value, full.code: None}


def test_a_condition_ended_by_a_turn_away_says_so(
    session_factory: sessionmaker[Session], researcher_client: TestClient
) -> None:
    t0 = utcnow() - timedelta(minutes=5)
    with session_factory() as session:
        experiment, (participant,) = timed_study(session, n=1)
        participant.external_id = "prolific-1"
        session.add(EnrolmentLink(experiment_id=experiment.id, slug="s", cap=10, enrolled=1, parameters=["PROLIFIC_PID"],
                                  full_code="FULL", max_wait_minutes=3))  # fmt: skip
        session.commit()
        enter_condition(session, participant, t0)  # no clip: the clock stands still from the start
        with pytest.raises(Conflict) as refused:
            labelling.next_queries(session, participant=participant, now=t0 + timedelta(minutes=3))
        assert refused.value.code == "left_study"
        session.expire_all()
        assert participant.assignments[0].ended_early == EarlyEnd.turned_away.value
        row = _sessions(session, experiment.id)[participant.code]
        assert (row["condition_1_ended_early"], row["condition_1_active_minutes"], row["turned_away_at"] != "") == (
            "turned_away", "0.0", True
        )
    html = researcher_client.get(f"/experiments/{experiment.id}/dashboard").text
    assert f"cut short: {EarlyEnd.turned_away.description}" in _dashboard_row(html, participant.code)


def test_a_run_ended_after_the_condition_s_time_leaves_it_unflagged(
    session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    """Its time was up before the run ended: the condition ran its time, whatever came after."""
    t0 = utcnow() - timedelta(minutes=2 * TIMED_MINUTES)
    with session_factory() as session:
        experiment, (participant,) = timed_study(session, n=1)
        add_rating_queries(session, run_id=participant.assignments[0].run_id, segment=real_segment, clip=real_clip, n=1)
        enter_condition(session, participant, t0)
        _label_one(session, participant, served_at=t0, answered_at=t0 + timedelta(minutes=1))
        _end_run(session, participant.assignments[0].run_id, "failed")
        with pytest.raises(Conflict, match="time is up"):
            labelling.next_queries(session, participant=participant, now=t0 + timedelta(minutes=TIMED_MINUTES + 1))
        session.expire_all()
        assert participant.assignments[0].ended_early is None
        assert _sessions(session, experiment.id)[participant.code]["condition_1_ended_early"] == ""


# --- migration 0009 ----------------------------------------------------------------------------------

_T = datetime(2024, 5, 1, 10, 0)  # naive UTC, as the database stores times


def _at(minutes: float) -> datetime:
    return _T + timedelta(minutes=minutes)


def test_migration_0009_flags_the_conditions_that_ended_early_and_downgrades(
    unmigrated_database_url: str
) -> None:
    from alembic import command

    url = unmigrated_database_url
    upgrade(url, "0008")
    meta = sa.MetaData()
    engine = sa.create_engine(url)
    meta.reflect(engine, only=["experiment", "run", "participant", "assignment"])
    experiment, run, participant, assignment = (meta.tables[n] for n in ("experiment", "run", "participant", "assignment"))
    base = dict(env_kwargs={}, instructions="", conditions=[], total_steps=10, queue_size=1, retrain_every=1,
                query_selection="uniform", break_minutes=1, practice_queries=0, ground_truth_meaningful=True,
                trainer_config={}, created_at=_T, archived=False)  # fmt: skip
    # (run status, participant turned away at, started, ends, finished, paused seconds): what each
    # condition's row held, and the cause 0009 finds.
    cases = [
        ("done", None, _at(0), _at(12), _at(13), 120.0, None),  # ran its 10 minutes, 2 paused
        ("failed", None, _at(0), _at(3), _at(4), 0.0, "run_failed"),  # ended dry after 3
        ("stopped", None, _at(0), _at(7), None, 60.0, "run_stopped"),  # ended dry after 6, time up screen
        ("done", None, _at(0), _at(5), _at(6), 0.0, "run_done"),
        ("queued", _at(5), _at(0), _at(10), _at(5), 300.0, "turned_away"),  # waited, then turned away
        ("running", None, _at(0), _at(10), None, 0.0, None),  # still going on
    ]
    with engine.begin() as db:
        db.execute(experiment.insert(), [dict(base, id=1, name="study", env_id="Hopper-v5", flow="study", condition_minutes=TIMED_MINUTES),
                                         dict(base, id=2, name="demo", env_id="Hopper-v5", flow="open", condition_minutes=1)])  # fmt: skip
        for i, (status, turned_away_at, started, ends, finished, paused_s, _) in enumerate(cases, start=1):
            db.execute(run.insert().values(id=i, experiment_id=1, feedback_kind="preference", class_labels=[], status=status,
                                           env_steps=0, total_steps=10, seed=0, created_at=_T))  # fmt: skip
            db.execute(participant.insert().values(id=i, token=f"t{i}", code=f"C{i}", experiment_id=1, stage_index=2,
                                                   created_at=_T, turned_away_at=turned_away_at))  # fmt: skip
            db.execute(assignment.insert().values(id=i, participant_id=i, run_id=i, position=0, started_at=started,
                                                  ends_at=ends, finished_at=finished, paused_s=paused_s, pauses=1))  # fmt: skip
        # The open flow's untimed condition, its run failed: never flagged.
        db.execute(run.insert().values(id=99, experiment_id=2, feedback_kind="preference", class_labels=[], status="failed",
                                       env_steps=0, total_steps=10, seed=0, created_at=_T))  # fmt: skip
        db.execute(participant.insert().values(id=99, token="t99", code="C99", experiment_id=2, stage_index=0, created_at=_T))
        db.execute(assignment.insert().values(id=99, participant_id=99, run_id=99, position=0, started_at=_at(0),
                                              finished_at=_at(1), paused_s=0.0, pauses=0))  # fmt: skip
    upgrade(url)
    with engine.connect() as db:
        found = dict(db.execute(sa.text("SELECT id, ended_early FROM assignment")).all())
    assert found == {**{i: case[-1] for i, case in enumerate(cases, start=1)}, 99: None}
    command.downgrade(alembic_config(url), "0008")
    with engine.connect() as db:
        assert "ended_early" not in {c["name"] for c in sa.inspect(db).get_columns("assignment")}
    engine.dispose()
    upgrade(url)  # and up again
