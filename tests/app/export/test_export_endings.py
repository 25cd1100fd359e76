"""The exports say what each participant got: when they arrived, finished, declined or were turned
away, the code their last page showed and which kind it was; labels.csv names the platform id;
the dashboard and consistency.csv count repeats shown and answered alike."""

from __future__ import annotations

import csv
import io
import uuid
from datetime import datetime, timedelta

from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition, dump_conditions
from app.dashboard import service as dashboard
from app.enrolment import service as enrolment
from app.export import tables
from app.models import AttentionCheck, Experiment, Label, Participant, Query, utcnow
from app.participants import flow
from app.raters import repeats
from tests.app.raters.test_repeats import query_of, rating_study
from tests.conftest import add_rating_queries
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData

CODES = {"completion_code": "DONE1", "declined_code": "NOPE2", "failed_check_code": "FAIL3", "full_code": "FULL4"}


def _csv(session: Session, experiment_id: int, table: str) -> list[dict[str, str]]:
    data = b"".join(tables.iter_csv(session, experiment_id=experiment_id, table=table))
    return list(csv.DictReader(io.StringIO(data.decode())))


def _iso(value: datetime) -> str:
    return tables.format_value(value)


def test_sessions_and_labels_say_what_each_participant_got(
    session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    t0 = utcnow()
    with session_factory() as session:
        experiment = Experiment(
            name="crowd", env_id="HalfCheetah-v5", env_kwargs={}, flow="study", practice_queries=0,
            conditions=dump_conditions([RatingCondition(n_classes=2)]), break_minutes=0,
            questionnaire_after_condition="", questionnaire_final="", attention_min_pass_rate=0.5,
        )  # fmt: skip
        session.add(experiment)
        session.commit()
        link = enrolment.open_link(
            session, experiment=experiment, now=t0,
            data=enrolment.parse_link({"cap": 10, "parameters": "PROLIFIC_PID",
                                       "completion_url": enrolment.PROLIFIC_COMPLETION_URL, **CODES}),
        )  # fmt: skip
        people = {
            name: enrolment.enrol(session, slug=link.slug, params={"PROLIFIC_PID": f"pid-{name}"},
                                  now=t0 + timedelta(seconds=i)).participant
            for i, name in enumerate(["done", "declined", "away", "failed", "working"])
        }  # fmt: skip
        last = flow.stages_of(session, people["done"])[-1].index
        t1 = t0 + timedelta(minutes=20)
        flow.enter_stage(session, participant=people["done"], index=last, now=t1)
        enrolment.decline(session, participant=people["declined"], from_stage=0, now=t1)
        enrolment.turn_away(session, participant=people["away"], now=t1)
        # One attention check, answered wrong: below the 0.5 pass rate.
        failed = people["failed"]
        (query_id,) = add_rating_queries(
            session, run_id=failed.assignments[0].run_id, segment=real_segment, clip=real_clip, n=1
        )
        query = session.get(Query, query_id)
        assert query is not None
        check = AttentionCheck(experiment_id=experiment.id, condition="rating-2", clip_id=query.clip_a_id, expected_class=0)
        session.add(check)
        session.flush()
        query.attention_check_id = check.id
        session.add(Label(client_id="check-1", query_id=query_id, participant_id=failed.id, run_id=query.run_id,
                          rating=1, attention_check=True, answered_at=t1))  # fmt: skip
        session.commit()
        flow.enter_stage(session, participant=failed, index=last, now=t1)
        for p in people.values():
            session.refresh(p)
        arrived = {name: p.created_at for name, p in people.items()}
        by_pid = {r["external_id"]: r for r in _csv(session, experiment.id, "sessions")}
        labels = _csv(session, experiment.id, "labels")

    def row(name: str) -> tuple[str, ...]:
        r = by_pid[f"pid-{name}"]
        return tuple(r[c] for c in ("arrived_at", "finished_at", "declined_at", "turned_away_at", "code_shown", "code_kind"))

    assert row("done") == (_iso(arrived["done"]), _iso(t1), "", "", "DONE1", "completion")
    assert row("declined") == (_iso(arrived["declined"]), "", _iso(t1), "", "NOPE2", "declined")
    assert row("away") == (_iso(arrived["away"]), "", "", _iso(t1), "FULL4", "full")
    assert row("failed") == (_iso(arrived["failed"]), _iso(t1), "", "", "FAIL3", "failed_checks")
    assert by_pid["pid-failed"]["attention_failed"] == "true"
    assert row("working") == (_iso(arrived["working"]), "", "", "", "", "")  # no last page yet: no code shown
    assert [(r["participant_code"], r["external_id"]) for r in labels] == [(failed.code, "pid-failed")]


def test_codes_in_the_export_are_the_ones_the_page_shows(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    """The page and the export take the code from one rule (enrolment.ending)."""
    with session_factory() as session:
        experiment = Experiment(name="crowd", env_id="HalfCheetah-v5", env_kwargs={}, flow="study",
                                conditions=dump_conditions([RatingCondition(n_classes=2)]))  # fmt: skip
        session.add(experiment)
        session.commit()
        link = enrolment.open_link(
            session, experiment=experiment, now=utcnow(),
            data=enrolment.parse_link({"cap": 3, "parameters": "PROLIFIC_PID", "completion_url": "",
                                       "completion_code": "DONE1", "declined_code": "NOPE2"}),  # full: the declined code
        )  # fmt: skip
        participant = enrolment.enrol(session, slug=link.slug, params={"PROLIFIC_PID": "p1"}, now=utcnow()).participant
        enrolment.turn_away(session, participant=participant, now=utcnow())
        (row,) = _csv(session, experiment.id, "sessions")
        token = participant.token
    assert (row["code_shown"], row["code_kind"]) == ("NOPE2", "full")
    assert ">NOPE2<" in client.get(f"/p/{token}").text


def test_the_dashboard_and_the_csv_count_repeats_shown_and_answered_alike(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip, n=12, share=0.5)
    answered_repeats = 0
    for _ in range(40):  # label until a second repeat comes on screen, and leave it unanswered
        served = client.get(f"/api/participant/{study.token}/next")
        assert served.status_code == 200, served.text
        query = query_of(session_factory, served.json()["query_id"])
        if query.repeat_of_query_id is not None and answered_repeats == 1:
            break
        answered_repeats += query.repeat_of_query_id is not None
        label = {"id": uuid.uuid4().hex, "query_id": query.id, "rating": 1}
        assert client.post(f"/api/participant/{study.token}/labels", json=label).status_code == 201
    else:
        raise AssertionError("no second repeat was served")
    with session_factory() as session:
        (mine,) = [r for r in repeats.consistency_rows(session, experiment_id=study.experiment_id) if r.repeats_shown]
        fields = dashboard.fields(dashboard.build(session, experiment_id=study.experiment_id, now=utcnow()))
        (row,) = [r for r in _csv(session, study.experiment_id, "consistency") if r["repeats_shown"] != "0"]
        summary = dashboard.summary(dashboard.build(session, experiment_id=study.experiment_id, now=utcnow()))
        assert session.scalar(select(Participant.id).where(Participant.token == study.token)) == mine.participant_id
    assert (mine.repeats_shown, mine.repeats_answered) == (2, 1)  # the one on screen is shown, not answered
    assert (row["repeats_shown"], row["repeats_answered"]) == ("2", "1")
    assert (fields[f"a-{mine.assignment_id}-repeats-shown"], fields[f"a-{mine.assignment_id}-repeats"]) == ("2", "1")
    (entry,) = [c for c in summary["consistency"] if c["repeats_shown"]]
    assert (entry["repeats_shown"], entry["repeats_answered"]) == (2, 1)
