"""CSV export: exact text (datasette style) on a study with fixed times, the zip, streaming."""

from __future__ import annotations

import asyncio
import csv
import io
import zipfile
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from types import SimpleNamespace

import pytest
from fastapi.responses import StreamingResponse
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.export import tables
from app.export import routes as export_routes
from app.models import (
    Assignment,
    Clip,
    Experiment,
    ExportRecord,
    Label,
    Metric,
    Participant,
    Query,
    QuestionnaireResponse,
    ResearcherAccount,
    Run,
    Segment,
)

T0 = datetime(2024, 5, 1, 10, 0, tzinfo=timezone.utc)


def at(minutes: float = 0, seconds: int = 0, microseconds: int = 0) -> datetime:
    return T0 + timedelta(minutes=minutes, seconds=seconds, microseconds=microseconds)


@dataclass(frozen=True)
class Ids:
    experiment: int
    r1: int
    r2: int
    q1: int
    q2: int
    c1: int
    c2: int
    c3: int
    s1: int
    s2: int
    s3: int
    l1: int
    l2: int
    l3: int


def _clip(session: Session, run: Run, true_return: float) -> Clip:
    segment = Segment(
        run_id=run.id, env_step=100, n_steps=30, observations=b"", actions=b"", qpos=b"", qvel=b"",
        true_return=true_return, created_at=T0,
    )  # fmt: skip
    session.add(segment)
    session.flush()
    clip = Clip(segment_id=segment.id, video=b"x", fps=20, n_frames=30, width=8, height=8, created_at=T0)
    session.add(clip)
    session.flush()
    return clip


def build_export_study(
    session: Session, *, ground_truth: bool = True, codes: tuple[str, str] = ("ABCD2345", "WXYZ6789")
) -> Ids:
    experiment = Experiment(
        name="export test", env_id="HalfCheetah-v5", env_kwargs={}, total_steps=4000,
        conditions=dump_conditions(
            [RatingCondition(n_classes=2, class_labels=("nul", "très bien")), PreferenceCondition()]
        ),
        ground_truth_meaningful=ground_truth, created_at=T0,
    )  # fmt: skip
    session.add(experiment)
    session.flush()
    r1 = Run(
        experiment_id=experiment.id, feedback_kind="rating", class_labels=["nul", "très bien"],
        status="done", env_steps=4000, total_steps=4000, seed=7, created_at=T0, started_at=T0, finished_at=at(120),
    )  # fmt: skip
    r2 = Run(
        experiment_id=experiment.id, feedback_kind="preference", class_labels=[], status="running",
        env_steps=1000, total_steps=4000, seed=8, created_at=T0, started_at=at(1),
    )  # fmt: skip
    session.add_all([r1, r2])
    session.flush()
    p = Participant(
        token=f"tok-{codes[0]}", code=codes[0], experiment_id=experiment.id, stage_index=3, stage_started_at=at(40),
        created_at=T0,
    )  # fmt: skip
    q = Participant(
        token=f"tok-{codes[1]}", code=codes[1], experiment_id=experiment.id, stage_index=0, created_at=at(0, 1)
    )
    session.add_all([p, q])
    session.flush()
    first = Assignment(
        participant_id=p.id, run_id=r1.id, position=0, started_at=at(1), ends_at=at(31), finished_at=at(31)
    )
    second = Assignment(participant_id=p.id, run_id=r2.id, position=1, started_at=at(41), ends_at=at(71))
    session.add_all([first, second])
    session.flush()
    c1, c2, c3 = _clip(session, r1, 12.5), _clip(session, r2, -3.25), _clip(session, r2, 4.0)
    q1 = Query(
        run_id=r1.id, kind="rating", status="answered", clip_a_id=c1.id, score=0.125, participant_id=p.id,
        created_at=T0,
    )
    q2 = Query(
        run_id=r2.id, kind="preference", status="answered", clip_a_id=c2.id, clip_b_id=c3.id, participant_id=p.id,
        created_at=T0,
    )  # fmt: skip
    session.add_all([q1, q2])
    session.flush()
    l1 = Label(
        client_id="a1", query_id=q1.id, participant_id=p.id, run_id=r1.id, rating=1, shown_at=at(2),
        client_shown_at=at(2, 0, 250_000), answered_at=at(2, 1, 234_500), response_ms=1234.5,
    )  # fmt: skip
    l2 = Label(
        client_id="a2", query_id=q2.id, participant_id=p.id, run_id=r2.id, preference=0.5, shown_at=at(42),
        answered_at=at(42, 3), response_ms=3000.0, undone_at=at(42, 5),
    )  # fmt: skip
    l3 = Label(
        client_id="a3", query_id=q2.id, participant_id=p.id, run_id=r2.id, preference=None, cant_tell=True,
        shown_at=at(42, 5), answered_at=at(43), response_ms=55000.0,
    )  # fmt: skip
    session.add_all([l1, l2, l3])
    session.flush()
    session.add_all([
        QuestionnaireResponse(
            participant_id=p.id, questionnaire="nasa-tlx", stage_index=2, assignment_id=first.id,
            answers={"demanding": 5, "frustrated": 2, "comment": 'c\'était dur, "vraiment"'}, submitted_at=at(32),
        ),
        QuestionnaireResponse(
            participant_id=p.id, questionnaire="comparison", stage_index=5, assignment_id=None,
            answers={"preferred": "rating"}, submitted_at=at(72),
        ),
    ])  # fmt: skip
    session.add_all([
        Metric(run_id=r1.id, step=200, name="reward_accuracy", value=0.875, created_at=at(20)),
        Metric(run_id=r1.id, step=200, name="reward_loss", value=0.25, created_at=at(20)),
        Metric(run_id=r1.id, step=100, name="reward_accuracy", value=0.5, created_at=at(10)),
        Metric(run_id=r1.id, step=150, name="true_episode_return", value=42.0, created_at=at(15)),
    ])  # fmt: skip
    session.commit()
    return Ids(experiment.id, r1.id, r2.id, q1.id, q2.id, c1.id, c2.id, c3.id, c1.segment_id, c2.segment_id,
               c3.segment_id, l1.id, l2.id, l3.id)  # fmt: skip


@pytest.fixture
def ids(session_factory: sessionmaker[Session]) -> Ids:
    with session_factory() as session:
        return build_export_study(session)


def table(session_factory: sessionmaker[Session], experiment_id: int, name: str) -> str:
    with session_factory() as session:
        data = b"".join(tables.iter_csv(session, experiment_id=experiment_id, table=name))
    return data.decode("utf-8")


def lines(*rows: str) -> str:
    return "".join(row + "\r\n" for row in rows)


# --- exact text -----------------------------------------------------------------------------


def test_labels_csv(session_factory: sessionmaker[Session], ids: Ids) -> None:
    i = ids
    assert table(session_factory, i.experiment, "labels") == lines(
        "label_id,client_id,participant_code,external_id,condition,feedback_kind,n_classes,run_id,query_id,query_kind,"
        "query_score,clip_ids,segment_ids,rating,rating_label,preference,cant_tell,skipped,practice,undone_at,"
        "shown_at,client_shown_at,answered_at,response_ms,true_return_a,true_return_b,repeat_of_query_id,"
        "repeats_label_id,attention_check,attention_passed",
        f"{i.l1},a1,ABCD2345,,rating-2,rating,2,{i.r1},{i.q1},rating,0.125,{i.c1},{i.s1},1,très bien,,false,false,"
        "false,,2024-05-01T10:02:00.000000Z,2024-05-01T10:02:00.250000Z,2024-05-01T10:02:01.234500Z,1234.5,12.5,,,,"
        "false,",
        f"{i.l2},a2,ABCD2345,,preference,preference,,{i.r2},{i.q2},preference,,{i.c2};{i.c3},{i.s2};{i.s3},,,0.5,"
        "false,false,false,2024-05-01T10:42:05.000000Z,2024-05-01T10:42:00.000000Z,,2024-05-01T10:42:03.000000Z,"
        "3000.0,-3.25,4.0,,,false,",
        f"{i.l3},a3,ABCD2345,,preference,preference,,{i.r2},{i.q2},preference,,{i.c2};{i.c3},{i.s2};{i.s3},,,,"
        "true,false,false,,2024-05-01T10:42:05.000000Z,,2024-05-01T10:43:00.000000Z,55000.0,-3.25,4.0,,,false,",
    )


SESSION_HEADER = ",".join(
    ["participant_code", "created_at", "stage_index", "stage_started_at", "condition_order"]
    + [f"condition_{n}_{c}" for n in (1, 2) for c in
       ["run_id", "condition", "started_at", "ends_at", "finished_at", "labels", "skipped", "labels_per_minute",
        "pauses", "paused_minutes", "active_minutes", "ended_early"]]
    + ["attention_checks", "attention_passed", "attention_pass_rate", "attention_failed"]
    + ["arrived_at", "turned_away_at", "finished_at", "code_shown", "code_kind", "session_ids"]  # how their study ended
    + ["external_id", "declined_at"]  # self-enrolment; these participants were added by hand
)  # fmt: skip


def sessions_table(session_factory: sessionmaker[Session], experiment_id: int, now: datetime) -> str:
    with session_factory() as session:
        data = b"".join(tables.iter_csv(session, experiment_id=experiment_id, table="sessions", now=now))
    return data.decode("utf-8")


def test_sessions_csv_has_a_column_group_per_condition(session_factory: sessionmaker[Session], ids: Ids) -> None:
    # Condition 1 finished after 30 minutes with one label: 1/30 a minute. Condition 2 ran out
    # (its end passed, no finish) with one label left after an undo (the can't-tell one): 1/30.
    assert table(session_factory, ids.experiment, "sessions") == lines(
        SESSION_HEADER,
        f"ABCD2345,2024-05-01T10:00:00.000000Z,3,2024-05-01T10:40:00.000000Z,rating-2;preference,"
        f"{ids.r1},rating-2,2024-05-01T10:01:00.000000Z,2024-05-01T10:31:00.000000Z,2024-05-01T10:31:00.000000Z,"
        f"1,0,0.03333333333333333,0,0.0,30.0,,"
        f"{ids.r2},preference,2024-05-01T10:41:00.000000Z,2024-05-01T11:11:00.000000Z,,1,0,0.03333333333333333,"
        "0,0.0,30.0,,0,0,,false,,,,,,,,",
        "WXYZ6789,2024-05-01T10:00:01.000000Z,0," + "," * 26 + "0,0,,false,,,,,,,,",
    )


def test_sessions_count_labels_given_for_real(session_factory: sessionmaker[Session], ids: Ids) -> None:
    """Practice, undone and skipped labels do not count (skips have their own column), nor
    labels of another participant; the rate runs to the finish, or to the end if that came first."""
    with session_factory() as session:
        p = session.scalars(select(Participant).where(Participant.code == "ABCD2345")).one()
        q = session.scalars(select(Participant).where(Participant.code == "WXYZ6789")).one()
        first = session.scalars(select(Assignment).where(Assignment.participant_id == p.id, Assignment.position == 0)).one()
        first.finished_at = at(45)  # left the "time is up" screen 14 minutes after the end
        extra = [
            {"rating": 0, "practice": True}, {"rating": 1, "undone_at": at(3)}, {"skipped": True},
            {"skipped": True, "undone_at": at(4)}, {"rating": 0}, {"rating": 1},
        ]
        for n, fields in enumerate(extra):
            session.add(Label(client_id=f"x{n}", query_id=ids.q1, participant_id=p.id, run_id=ids.r1,
                              answered_at=at(5), **fields))  # fmt: skip
        session.add(Label(client_id="other", query_id=ids.q1, participant_id=q.id, run_id=ids.r1, rating=1))
        session.commit()
    rows = list(csv.DictReader(io.StringIO(table(session_factory, ids.experiment, "sessions"))))
    assert [(r["condition_1_labels"], r["condition_1_skipped"], r["condition_1_labels_per_minute"]) for r in rows] == [
        ("3", "1", "0.1"), ("", "", ""),  # 3 labels over the 30 minutes to the end
    ]


def test_sessions_rate_is_blank_while_a_condition_runs(session_factory: sessionmaker[Session], ids: Ids) -> None:
    # At 10:50 the second condition (10:41 to 11:11) is still running; at 11:11 its time is up.
    running = list(csv.DictReader(io.StringIO(sessions_table(session_factory, ids.experiment, at(50)))))
    assert (running[0]["condition_2_labels"], running[0]["condition_2_labels_per_minute"]) == ("1", "")
    assert running[0]["condition_1_labels_per_minute"] == "0.03333333333333333"
    over = list(csv.DictReader(io.StringIO(sessions_table(session_factory, ids.experiment, at(71)))))
    assert over[0]["condition_2_labels_per_minute"] == "0.03333333333333333"


def test_questionnaires_csv_has_a_row_per_item(session_factory: sessionmaker[Session], ids: Ids) -> None:
    assert table(session_factory, ids.experiment, "questionnaires") == lines(
        "participant_code,questionnaire,stage_index,run_id,condition,item_id,answer,submitted_at",
        f"ABCD2345,nasa-tlx,2,{ids.r1},rating-2,demanding,5,2024-05-01T10:32:00.000000Z",
        f"ABCD2345,nasa-tlx,2,{ids.r1},rating-2,frustrated,2,2024-05-01T10:32:00.000000Z",
        f'ABCD2345,nasa-tlx,2,{ids.r1},rating-2,comment,"c\'était dur, ""vraiment""",2024-05-01T10:32:00.000000Z',
        "ABCD2345,comparison,5,,,preferred,rating,2024-05-01T11:12:00.000000Z",
    )


def test_runs_csv(session_factory: sessionmaker[Session], ids: Ids) -> None:
    assert table(session_factory, ids.experiment, "runs") == lines(
        "run_id,condition,feedback_kind,n_classes,class_labels,status,env_steps,total_steps,seed,created_at,"
        "started_at,finished_at,labels,final_reward_accuracy,final_reward_loss,final_true_episode_return,error",
        f'{ids.r1},rating-2,rating,2,"[""nul"", ""très bien""]",done,4000,4000,7,2024-05-01T10:00:00.000000Z,'
        "2024-05-01T10:00:00.000000Z,2024-05-01T12:00:00.000000Z,1,0.875,0.25,42.0,",
        f"{ids.r2},preference,preference,,[],running,1000,4000,8,2024-05-01T10:00:00.000000Z,"
        "2024-05-01T10:01:00.000000Z,,1,,,,",  # the undone label does not count
    )


def test_metrics_csv_in_step_order(session_factory: sessionmaker[Session], ids: Ids) -> None:
    assert table(session_factory, ids.experiment, "metrics") == lines(
        "run_id,step,name,value,created_at",
        f"{ids.r1},100,reward_accuracy,0.5,2024-05-01T10:10:00.000000Z",
        f"{ids.r1},150,true_episode_return,42.0,2024-05-01T10:15:00.000000Z",
        f"{ids.r1},200,reward_accuracy,0.875,2024-05-01T10:20:00.000000Z",
        f"{ids.r1},200,reward_loss,0.25,2024-05-01T10:20:00.000000Z",
    )


def test_true_returns_left_out_where_they_mean_nothing(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        other = build_export_study(session, ground_truth=False)
    labels = list(csv.DictReader(io.StringIO(table(session_factory, other.experiment, "labels"))))
    assert {(row["true_return_a"], row["true_return_b"]) for row in labels} == {("", "")}
    runs = list(csv.DictReader(io.StringIO(table(session_factory, other.experiment, "runs"))))
    assert runs[0]["final_true_episode_return"] == ""


def test_an_experiment_exports_only_its_own_rows(session_factory: sessionmaker[Session], ids: Ids) -> None:
    with session_factory() as session:
        build_export_study(session, codes=("EFGH2345", "STUV6789"))  # another experiment, same shape
    for name in tables.TABLES:
        rows = list(csv.DictReader(io.StringIO(table(session_factory, ids.experiment, name))))
        if "run_id" in rows[0]:
            assert {r["run_id"] for r in rows} <= {str(ids.r1), str(ids.r2), ""}, name


def test_every_time_is_iso_8601_utc(session_factory: sessionmaker[Session], ids: Ids) -> None:
    seen = 0
    for name in tables.TABLES:
        for row in csv.DictReader(io.StringIO(table(session_factory, ids.experiment, name))):
            for column, value in row.items():
                if column.endswith("_at") and value:
                    assert value.endswith("Z"), (name, column, value)
                    assert datetime.fromisoformat(value).utcoffset() == timedelta(0)
                    seen += 1
    assert seen > 20


def test_format_value() -> None:
    paris = timezone(timedelta(hours=2))
    assert tables.format_value(datetime(2024, 5, 1, 12, 0, tzinfo=paris)) == "2024-05-01T10:00:00.000000Z"
    assert [tables.format_value(v) for v in (None, True, False, 0, 0.5, "é", ["a"])] == [
        "", "true", "false", "0", "0.5", "é", '["a"]',
    ]  # fmt: skip
    with pytest.raises(ValueError):
        tables.format_value(datetime(2024, 5, 1))


# --- streaming ------------------------------------------------------------------------------


def test_tables_stream_in_chunks_of_rows(
    session_factory: sessionmaker[Session], ids: Ids, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole = {name: table(session_factory, ids.experiment, name) for name in tables.TABLES}
    monkeypatch.setattr(tables, "CHUNK_ROWS", 1)
    with session_factory() as session:
        chunks = tables.iter_csv(session, experiment_id=ids.experiment, table="labels")
        first = next(chunks).decode()
        assert first.count("\r\n") == 2  # the header and one row: nothing more was read yet
        rest = list(chunks)
    assert len(rest) == 2
    assert first + b"".join(rest).decode() == whole["labels"]
    for name in tables.TABLES:  # a participant's rows split across batches still make one row
        assert table(session_factory, ids.experiment, name) == whole[name], name




def test_csv_route(researcher_client: TestClient, session_factory: sessionmaker[Session], ids: Ids) -> None:
    response = researcher_client.get(f"/experiments/{ids.experiment}/export/labels.csv")
    assert response.status_code == 200
    assert response.headers["content-type"] == "text/csv; charset=utf-8"
    disposition = response.headers["content-disposition"]
    assert disposition.startswith(f'attachment; filename="rbrl-experiment-{ids.experiment}-labels-')
    assert disposition.endswith('Z.csv"')
    assert "content-length" not in response.headers  # streamed, not built whole
    assert response.content.decode("utf-8") == table(session_factory, ids.experiment, "labels")
    assert "très bien".encode() in response.content and not response.content.startswith(b"\xef\xbb\xbf")


def test_routes_return_streaming_responses(session_factory: sessionmaker[Session], ids: Ids) -> None:
    request = SimpleNamespace(app=SimpleNamespace(state=SimpleNamespace(session_factory=session_factory)))
    with session_factory() as session:  # a real account: each export is logged under it
        account = ResearcherAccount(username="researcher", password_hash="-")
        session.add(account)
        session.commit()

    async def collect(response: StreamingResponse) -> list[bytes]:
        return [chunk async for chunk in response.body_iterator]  # type: ignore[misc]

    with session_factory() as session:
        response = export_routes.export_table(
            ids.experiment, "metrics", request, session, account  # type: ignore[arg-type]
        )
        assert isinstance(response, StreamingResponse)
        assert b"".join(asyncio.run(collect(response))).decode() == table(session_factory, ids.experiment, "metrics")
        archive = export_routes.export_zip(ids.experiment, request, session, account)  # type: ignore[arg-type]
        assert isinstance(archive, StreamingResponse)
        assert len(asyncio.run(collect(archive))) > 1


def test_zip_holds_the_same_csvs(researcher_client: TestClient, ids: Ids) -> None:
    response = researcher_client.get(f"/experiments/{ids.experiment}/export.zip")
    assert response.status_code == 200
    assert response.headers["content-type"] == "application/zip"
    assert response.headers["content-disposition"].startswith(
        f'attachment; filename="rbrl-experiment-{ids.experiment}-all-'
    )
    archive = zipfile.ZipFile(io.BytesIO(response.content))
    assert archive.testzip() is None
    assert archive.namelist() == [f"{name}.csv" for name in tables.TABLES]
    for info in archive.infolist():
        assert info.flag_bits & 0x08  # sizes after the data: written as a stream
        single = researcher_client.get(f"/experiments/{ids.experiment}/export/{info.filename}")
        assert archive.read(info) == single.content, info.filename


def test_unknown_table_or_experiment_is_404(researcher_client: TestClient, ids: Ids) -> None:
    assert researcher_client.get(f"/experiments/{ids.experiment}/export/secrets.csv").status_code == 404
    assert researcher_client.get("/experiments/999/export/labels.csv").status_code == 404
    assert researcher_client.get("/experiments/999/export.zip").status_code == 404


@pytest.mark.parametrize(
    "path", ["/experiments/{e}/export/labels.csv", "/experiments/{e}/export/sessions.csv", "/experiments/{e}/export.zip"]
)
def test_export_refuses_anonymous_requests_with_401(
    client: TestClient, session_factory: sessionmaker[Session], ids: Ids, path: str
) -> None:
    """As docs/security.md says: without a session the CSV exports answer 401, not the login page."""
    url = path.format(e=ids.experiment)
    for accept in ("text/csv", "application/json", "text/html,*/*"):
        response = client.get(url, headers={"Accept": accept}, follow_redirects=False)
        assert response.status_code == 401, accept
        assert response.json()["detail"] == "researcher login required"
    with session_factory() as session:
        assert session.scalar(select(func.count(ExportRecord.id))) == 0  # no export was logged
    # The experiment's HTML pages still send a browser to the login.
    page = client.get(f"/experiments/{ids.experiment}", follow_redirects=False)
    assert page.status_code == 303 and page.headers["location"].startswith("/login")


@pytest.mark.parametrize(
    ("text", "exported"),
    [("=HYPERLINK(\"x\")", "'=HYPERLINK(\"x\")"), ("+1", "'+1"), ("-2", "'-2"), ("@SUM(A1)", "'@SUM(A1)"),
     (" =1+1", "' =1+1"), ("\n=1+1", "'\n=1+1"), ("\r\n @x", "'\r\n @x"), ("\u00a0=x", "'\u00a0=x"),
     ("\uff1dSUM(A1)", "'\uff1dSUM(A1)"), ("\tx", "'\tx"), ("-a1b2c3d4", "'-a1b2c3d4"),
     ("fine", "fine"), ("a=b", "a=b"), ("", ""), (7, 7), (-3.25, -3.25)],
)
def test_text_that_looks_like_a_formula_is_escaped(text: object, exported: object) -> None:
    assert tables.escape_text(text) == exported


def test_every_text_cell_of_every_table_is_escaped_by_the_one_rule(
    session_factory: sessionmaker[Session], ids: Ids
) -> None:
    with session_factory() as session:
        session.get(Label, ids.l1).client_id = "-cmd-1234"  # a client id may begin with "-"
        response = session.scalars(select(QuestionnaireResponse).where(QuestionnaireResponse.stage_index == 2)).one()
        response.answers = {**response.answers, "comment": " =HYPERLINK(\"http://x\")", "other": "\n=1+2"}
        session.commit()
    labels = list(csv.DictReader(io.StringIO(table(session_factory, ids.experiment, "labels"))))
    assert labels[0]["client_id"] == "'-cmd-1234"
    assert labels[1]["true_return_a"] == "-3.25"  # a number, not text: as it is
    answers = {
        row["item_id"]: row["answer"]
        for row in csv.DictReader(io.StringIO(table(session_factory, ids.experiment, "questionnaires")))
    }
    assert answers["comment"] == "' =HYPERLINK(\"http://x\")" and answers["other"] == "'\n=1+2"
