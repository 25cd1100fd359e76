"""Attention checks: served at the set rate, never trained on nor counted as labels, pass rate per
participant (dashboard, export), the threshold's end code, and the researcher's checks refused
when wrong (nothing stored)."""

from __future__ import annotations

import csv
import io
import uuid
from collections.abc import Callable
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition
from app.dashboard import service as dashboard
from app.enrolment import service as enrolment
from app.errors import Conflict, Invalid, NotFound
from app.export import tables
from app.models import AttentionCheck, Experiment, Label, Participant, Query, utcnow
from app.raters import attention
from tests.app.raters.test_repeats import label_all, query_of
from tests.conftest import CLASSES, Study, make_study
from trainer import store
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData

GOOD = 3  # the class every rating check here must be rated in


def experiment_of(session: Session, study: Study) -> Experiment:
    experiment = session.get(Experiment, study.experiment_id)
    assert experiment is not None
    return experiment


def clip_ids(session: Session, study: Study) -> list[int]:
    """The study's clips (clip_a of each of its queued queries)."""
    return [query_of_session(session, q).clip_a_id for q in study.query_ids]


def query_of_session(session: Session, query_id: int) -> Query:
    query = session.get(Query, query_id)
    assert query is not None
    return query


def with_checks(session_factory: sessionmaker[Session], study: Study, *, share: float, threshold: float | None) -> int:
    """Turn checks on for the study's experiment, with one check; its id."""
    with session_factory() as session:
        experiment = experiment_of(session, study)
        experiment.attention_share = share
        experiment.attention_min_pass_rate = threshold
        session.commit()
        clips = clip_ids(session, study)
        if experiment.conditions[0]["kind"] == "rating":
            check = attention.add_rating_check(
                session, experiment=experiment, condition="rating-4", clip_id=clips[0], expected_class=GOOD,
                now=utcnow(),
            )
        else:
            check = attention.add_preference_check(
                session, experiment=experiment, preferred_clip_id=clips[0], other_clip_id=clips[1], now=utcnow()
            )
        return check.id


def rating_study(session_factory, segment, clip, n: int = 20) -> Study:  # type: ignore[no-untyped-def]
    return make_study(
        session_factory, condition=RatingCondition(n_classes=4, class_labels=tuple(CLASSES)), segment=segment,
        clip=clip, n_queries=n,
    )  # fmt: skip


def answer_checks(passing: Callable[[int], bool]) -> Callable[[Query], dict]:
    """Ordinary queries get class 1; the n-th check (from 0) the known class if passing(n)."""
    seen: list[int] = []

    def answer(query: Query) -> dict:
        if query.attention_check_id is None:
            return {"rating": 1}
        seen.append(query.id)
        return {"rating": GOOD if passing(len(seen) - 1) else 0}

    return answer


def test_checks_are_served_at_the_set_rate_never_two_in_a_row_never_in_practice(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip)
    check_id = with_checks(session_factory, study, share=0.2, threshold=None)
    shown = label_all(client, session_factory, study.token, answer_checks(lambda n: True))
    queries = [q for q, _ in shown]
    checks = [q for q in queries if q.attention_check_id is not None]
    # 20 ordinary queries; a check whenever it stays within a fifth of all: 5 of 25.
    assert len(queries) - len(checks) == 20 and len(checks) == 5
    assert all(q.attention_check_id == check_id and q.kind == "rating" for q in checks)
    for before, after in zip(queries, queries[1:]):
        assert not (before.attention_check_id and after.attention_check_id), "two checks in a row"
    with session_factory() as session:
        clip = session.get(AttentionCheck, check_id).clip_id  # type: ignore[union-attr]
    assert all(q.clip_a_id == clip for q in checks)


def test_checks_are_not_served_without_a_share_or_in_the_practice_round(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip, n=8)
    with_checks(session_factory, study, share=0.0, threshold=None)
    shown = label_all(client, session_factory, study.token, lambda q: {"rating": 1})
    assert len(shown) == 8 and all(q.attention_check_id is None for q, _ in shown)


def test_check_answers_never_train_and_are_not_counted_as_labels(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip, n=8)
    with_checks(session_factory, study, share=0.2, threshold=None)
    counters = []
    for _ in range(40):
        response = client.get(f"/api/participant/{study.token}/next")
        if response.status_code == 204:
            break
        query = query_of(session_factory, response.json()["query_id"])
        posted = client.post(
            f"/api/participant/{study.token}/labels",
            json={"id": uuid.uuid4().hex, "query_id": query.id, "rating": GOOD if query.attention_check_id else 1},
        )
        assert posted.status_code == 201
        counters.append((query.attention_check_id is not None, posted.json()["labels_given"]))
    n_checks = sum(is_check for is_check, _ in counters)
    assert n_checks == 2  # 8 ordinary, 2 checks
    # The counter goes up for ordinary labels only: after each check it shows the same number.
    expected, given = [], 0
    for is_check, _ in counters:
        given += not is_check
        expected.append((is_check, given))
    assert counters == expected
    with session_factory() as session:
        stored = list(session.scalars(select(Label).where(Label.run_id == study.run_id)))
        checks = {label.id for label in stored if label.attention_check}
        assert len(stored) == 10 and len(checks) == 2  # every answer is kept
        # The trainer trains on the 8 ordinary labels only.
        assert store.trainable_label_stats(session, run_id=study.run_id)[0] == 8
        ids = store.trainable_label_ids(session, run_id=study.run_id, kind="rating")
        assert len(ids) == 8 and not checks & set(ids)
        board = dashboard.build(session, experiment_id=study.experiment_id, now=utcnow())
        assert board.runs[0].labels == 8
        assert [c.count for c in board.runs[0].classes or []] == [0, 8, 0, 0]  # no check's "good" among them
        assert (board.rates[0].labels, board.rates[0].skipped) == (8, 0)  # the participant's own row
        sessions = list(csv.DictReader(io.StringIO(
            b"".join(tables.iter_csv(session, experiment_id=study.experiment_id, table="sessions")).decode()
        )))  # fmt: skip
        labels = list(csv.DictReader(io.StringIO(
            b"".join(tables.iter_csv(session, experiment_id=study.experiment_id, table="labels")).decode()
        )))  # fmt: skip
    mine = next(r for r in sessions if r["condition_1_labels"] == "8")
    assert (mine["attention_checks"], mine["attention_passed"], mine["attention_pass_rate"]) == ("2", "2", "1.0")
    marked = {int(r["label_id"]): (r["attention_check"], r["attention_passed"]) for r in labels}
    assert {i for i, (is_check, _) in marked.items() if is_check == "true"} == checks
    assert all(marked[i] == ("true", "true") for i in checks)
    assert all(passed == "" for is_check, passed in marked.values() if is_check == "false")


def test_pass_rate_counts_skips_as_not_passed_and_leaves_undone_answers_out(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip, n=16)
    with_checks(session_factory, study, share=0.25, threshold=0.6)
    check_answers = [{"rating": GOOD}, {"rating": 0}, {"skip": True}, {"rating": GOOD}, {"rating": GOOD}]
    answered_checks = 0
    undone_once = False
    for _ in range(60):
        response = client.get(f"/api/participant/{study.token}/next")
        if response.status_code == 204:
            break
        query = query_of(session_factory, response.json()["query_id"])
        label_id = uuid.uuid4().hex
        if query.attention_check_id is None:
            body: dict = {"rating": 1}
        elif not undone_once:
            # A wrong answer taken back: it is kept, but its check is asked again and it counts no more.
            body = {"rating": 0}
        else:
            body = check_answers[answered_checks]
        posted = client.post(f"/api/participant/{study.token}/labels", json={"id": label_id, "query_id": query.id, **body})
        assert posted.status_code == 201, posted.text
        if query.attention_check_id is not None:
            if not undone_once:
                assert client.delete(f"/api/participant/{study.token}/labels/{label_id}").status_code == 200
                undone_once = True
            else:
                answered_checks += 1
    assert answered_checks == 5
    with session_factory() as session:
        experiment = experiment_of(session, study)
        results = {r.participant_code: r for r in attention.results(session, experiment=experiment)}
        other_code = session.scalar(select(Participant.code).where(Participant.token == study.other_token))
        mine = next(r for code, r in results.items() if code != other_code)
        # 3 of 5 passed: the wrong class and the skip did not; the undone answer is not counted.
        assert (mine.answered, mine.passed, mine.pass_rate, mine.failed) == (5, 3, 0.6, False)
        other = results[other_code]
        assert (other.answered, other.passed, other.pass_rate, other.failed) == (0, 0, None, False)
        experiment.attention_min_pass_rate = 0.61
        session.commit()
        assert attention.results(session, experiment=experiment)[0].failed is True
        experiment.attention_min_pass_rate = None  # no threshold: only measured, nobody fails
        session.commit()
        assert not any(r.failed for r in attention.results(session, experiment=experiment))
        experiment.attention_min_pass_rate = 0.8
        session.commit()
        board = dashboard.build(session, experiment_id=study.experiment_id, now=utcnow())
        fields = dashboard.fields(board)
        summary = dashboard.summary(board)
    p = f"att-{mine.participant_id}"
    assert (fields[f"{p}-answered"], fields[f"{p}-passed"], fields[f"{p}-rate"], fields[f"{p}-state"]) == (
        "5", "3", "60%", "failed",
    )
    assert {"participant_code": mine.participant_code, "answered": 5, "passed": 3, "pass_rate": 0.6, "failed": True}.items() <= next(
        a for a in summary["attention"] if a["participant_id"] == mine.participant_id
    ).items()


def test_a_preference_check_passes_when_the_known_clip_is_preferred_on_either_side(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = make_study(session_factory, condition=PreferenceCondition(), segment=real_segment, clip=real_clip, n_queries=20)
    check_id = with_checks(session_factory, study, share=0.25, threshold=None)
    with session_factory() as session:
        check = session.get(AttentionCheck, check_id)
        assert check is not None
        preferred = check.clip_id
    answers = iter([None, 0.5, "wrong"] + ["right"] * 10)

    def answer(query: Query) -> dict:
        if query.attention_check_id is None:
            return {"preference": 0}
        kind = next(answers)
        if kind is None or kind == 0.5:
            return {"preference": kind}  # "can't tell", "equally good": neither passes
        right = 0.0 if query.clip_a_id == preferred else 1.0
        return {"preference": right if kind == "right" else 1.0 - right}

    shown = label_all(client, session_factory, study.token, answer)
    checks = [q for q, _ in shown if q.attention_check_id is not None]
    assert len(checks) == 6
    with session_factory() as session:
        result = attention.results(session, experiment=experiment_of(session, study))[0]
    assert (result.answered, result.passed) == (6, 3)


def test_the_failed_check_code_ends_the_study_of_who_failed(
    session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip, n=4)
    with_checks(session_factory, study, share=0.2, threshold=0.5)
    with session_factory() as session:
        experiment = experiment_of(session, study)
        experiment.flow = "study"  # the open flow shows no completion codes: its link refuses them
        enrolment.open_link(
            session, experiment=experiment, now=utcnow(),
            data=enrolment.parse_link({
                "cap": "10", "parameters": "PROLIFIC_PID", "completion_code": "DONE1",
                "completion_url": "https://app.prolific.com/submissions/complete?cc={code}",
                "declined_code": "NOPE1", "failed_check_code": "FAIL1",
            }),
        )  # fmt: skip
        participant = session.scalars(select(Participant).where(Participant.token == study.token)).one()
        participant.external_id = "abc123"
        check = session.scalars(select(AttentionCheck)).one()
        query = Query(
            run_id=study.run_id, kind="rating", clip_a_id=check.clip_id, status="answered",
            participant_id=participant.id, attention_check_id=check.id,
        )  # fmt: skip
        session.add(query)
        session.flush()
        label = Label(
            client_id="c1", query_id=query.id, participant_id=participant.id, run_id=study.run_id, rating=0,
            attention_check=True,
        )  # fmt: skip
        session.add(label)
        session.commit()
        failed = enrolment.completion(session, participant=participant)
        assert failed is not None
        assert (failed.code, failed.failed_checks) == ("FAIL1", True)
        assert failed.redirect_url == "https://app.prolific.com/submissions/complete?cc=FAIL1"
        label.rating = GOOD  # passed after all
        session.commit()
        passed = enrolment.completion(session, participant=participant)
        assert passed is not None and (passed.code, passed.failed_checks) == ("DONE1", False)


def test_wrong_checks_are_refused_and_nothing_is_stored(
    session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip, n=2)
    other = make_study(session_factory, condition=PreferenceCondition(), segment=real_segment, clip=real_clip, n_queries=1)
    with session_factory() as session:
        experiment = experiment_of(session, study)
        clip = clip_ids(session, study)[0]
        with pytest.raises(Invalid, match="4 classes"):
            attention.add_rating_check(
                session, experiment=experiment, condition="rating-4", clip_id=clip, expected_class=4, now=utcnow()
            )
        with pytest.raises(Invalid, match="no condition 'rating-2'"):
            attention.add_rating_check(
                session, experiment=experiment, condition="rating-2", clip_id=clip, expected_class=0, now=utcnow()
            )
        with pytest.raises(Invalid, match="no condition 'preference'"):
            attention.add_preference_check(
                session, experiment=experiment, preferred_clip_id=clip, other_clip_id=clip + 1, now=utcnow()
            )
        with pytest.raises(NotFound):
            attention.add_rating_check(
                session, experiment=experiment, condition="rating-4", clip_id=10**9, expected_class=0, now=utcnow()
            )
        # A clip of another task.
        other_experiment = experiment_of(session, other)
        other_experiment.env_id = "Hopper-v5"
        session.commit()
        with pytest.raises(Invalid, match="another task"):
            attention.add_preference_check(
                session, experiment=other_experiment, preferred_clip_id=clip, other_clip_id=clip_ids(session, other)[0],
                now=utcnow(),
            )
        experiment.started_at = utcnow() - timedelta(minutes=1)
        session.commit()
        with pytest.raises(Conflict, match="started"):
            attention.add_rating_check(
                session, experiment=experiment, condition="rating-4", clip_id=clip, expected_class=0, now=utcnow()
            )
        assert session.scalar(select(func.count(AttentionCheck.id))) == 0
