"""Re-shown clips for rater consistency: how repeats are served, marked, measured and trained on."""

from __future__ import annotations

import csv
import io
import uuid
from collections.abc import Callable

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition
from app.dashboard import service as dashboard
from app.experiments import forms
from app.export import tables
from app.models import Experiment, Label, Query, utcnow
from app.raters import repeats
from app.raters.agreement import retest_agreement
from tests.app.experiments.test_forms import experiment_form
from tests.conftest import CLASSES, make_study
from trainer import store
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData

Answer = int | float | None


def set_repeats(session_factory: sessionmaker[Session], experiment_id: int, share: float, train: bool = False) -> None:
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        assert experiment is not None
        experiment.repeat_share = share
        experiment.repeats_train = train
        session.commit()


def query_of(session_factory: sessionmaker[Session], query_id: int) -> Query:
    with session_factory() as session:
        query = session.get(Query, query_id)
        assert query is not None
        return query


def label_all(
    client: TestClient, session_factory: sessionmaker[Session], token: str, answer: Callable[[Query], dict]
) -> list[tuple[Query, str]]:
    """Label everything served until nothing is left: (query, label client id) in the order shown."""
    shown = []
    for _ in range(200):
        response = client.get(f"/api/participant/{token}/next")
        if response.status_code == 204:
            return shown
        assert response.status_code == 200, response.text
        query = query_of(session_factory, response.json()["query_id"])
        label_id = uuid.uuid4().hex
        posted = client.post(
            f"/api/participant/{token}/labels", json={"id": label_id, "query_id": query.id, **answer(query)}
        )
        assert posted.status_code == 201, posted.text
        shown.append((query, label_id))
    raise AssertionError("the queries never ran out")


def rating_study(session_factory, segment, clip, n: int = 20, share: float = 0.25):  # type: ignore[no-untyped-def]
    study = make_study(
        session_factory, condition=RatingCondition(n_classes=4, class_labels=tuple(CLASSES)), segment=segment,
        clip=clip, n_queries=n,
    )  # fmt: skip
    set_repeats(session_factory, study.experiment_id, share)
    return study


def test_repeats_are_ordinary_queries_now_and_then_never_two_in_a_row(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip)
    shown = label_all(client, session_factory, study.token, lambda q: {"rating": q.clip_a_id % 4})
    queries = [q for q, _ in shown]
    repeated = [q for q in queries if q.repeat_of_query_id is not None]
    originals = [q for q in queries if q.repeat_of_query_id is None]
    assert len(originals) == 20
    # A quarter of what was shown, give or take the one being decided while the page preloads.
    assert 5 <= len(repeated) <= 7, len(repeated)
    for before, after in zip(queries, queries[1:]):
        assert not (before.repeat_of_query_id and after.repeat_of_query_id), "two repeats in a row"
    position = {q.id: i for i, q in enumerate(queries)}
    for repeat in repeated:
        original = query_of(session_factory, repeat.repeat_of_query_id)  # type: ignore[arg-type]
        assert (repeat.kind, repeat.clip_a_id, repeat.clip_b_id, repeat.run_id) == (
            original.kind, original.clip_a_id, original.clip_b_id, original.run_id,
        )
        assert original.participant_id == repeat.participant_id
        assert position[original.id] < position[repeat.id] - 1, "never the one just labelled"
    assert len({r.repeat_of_query_id for r in repeated}) == len(repeated)  # each clip repeated once at most
    # The other participant of the same run got none of this participant's repeats.
    other = label_all(client, session_factory, study.other_token, lambda q: {"rating": 0})
    assert all(q.participant_id != queries[0].participant_id for q, _ in other)


def test_without_a_repeat_share_nothing_is_repeated(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip, n=12, share=0.0)
    shown = label_all(client, session_factory, study.token, lambda q: {"rating": 1})
    assert len(shown) == 12 and all(q.repeat_of_query_id is None for q, _ in shown)


def test_agreement_per_participant_on_the_dashboard_and_in_the_exports(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip)
    first: dict[int, int] = {}  # clip id -> first rating
    flips = iter([True, False])  # the first repeat answered one class higher, the others the same

    def answer(query: Query) -> dict:
        if query.repeat_of_query_id is None:
            first[query.clip_a_id] = query.id % 3
            return {"rating": first[query.clip_a_id]}
        return {"rating": first[query.clip_a_id] + (1 if next(flips, False) else 0)}

    shown = label_all(client, session_factory, study.token, answer)
    pairs = []
    for query, _ in shown:
        if query.repeat_of_query_id is not None:
            original = query_of(session_factory, query.repeat_of_query_id)
            pairs.append((original.id % 3, original.id % 3 + (1 if not pairs else 0)))
    expected = retest_agreement("rating", pairs, n_classes=4)
    assert expected.kappa is not None and expected.kappa < 1

    with session_factory() as session:
        rows = repeats.consistency_rows(session, experiment_id=study.experiment_id)
    mine = next(r for r in rows if r.repeats_shown)
    assert mine.agreement == expected and mine.repeats_shown == len(pairs) and mine.condition == "rating-4"
    assert [r.agreement.pairs for r in rows if r is not mine] == [0]  # the other participant: nothing yet

    with session_factory() as session:
        board = dashboard.build(session, experiment_id=study.experiment_id, now=utcnow())
    summary = dashboard.summary(board)
    (entry,) = [c for c in summary["consistency"] if c["pairs"]]
    assert entry["kappa"] == pytest.approx(expected.kappa) and entry["pairs"] == len(pairs)
    assert summary["fields"][f"a-{mine.assignment_id}-consistency"] == dashboard.format_agreement(expected)
    assert summary["fields"][f"a-{mine.assignment_id}-consistency"].startswith(f"κ {expected.kappa:.2f}")

    with session_factory() as session:
        table = b"".join(tables.iter_csv(session, experiment_id=study.experiment_id, table="consistency"))
        labels = b"".join(tables.iter_csv(session, experiment_id=study.experiment_id, table="labels"))
        stored = {label.client_id: label for label in session.scalars(select(Label))}
    (row,) = [r for r in csv.DictReader(io.StringIO(table.decode())) if r["pairs"] != "0"]
    assert float(row["kappa"]) == pytest.approx(expected.kappa)
    assert float(row["agreement"]) == pytest.approx(expected.agreement)
    assert row["repeats_shown"] == str(len(pairs)) and row["condition_number"] == "1" and row["decisive"] == ""
    # labels.csv: each repeat names the query it re-shows and the label it repeats; others neither.
    by_client = {r["client_id"]: r for r in csv.DictReader(io.StringIO(labels.decode()))}
    originals = {label.query_id: label.id for label in stored.values()}
    for query, client_id in shown:
        line = by_client[client_id]
        if query.repeat_of_query_id is None:
            assert line["repeat_of_query_id"] == "" and line["repeats_label_id"] == ""
        else:
            assert line["repeat_of_query_id"] == str(query.repeat_of_query_id)
            assert line["repeats_label_id"] == str(originals[query.repeat_of_query_id])


def test_the_trainer_learns_from_first_answers_unless_told_otherwise(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip, n=12, share=0.5)
    shown = label_all(client, session_factory, study.token, lambda q: {"rating": 2})
    with session_factory() as session:
        ids = {label.client_id: label.id for label in session.scalars(select(Label))}
    first_answers = sorted(ids[c] for q, c in shown if q.repeat_of_query_id is None)
    everything = sorted(ids[c] for _, c in shown)
    assert len(everything) > len(first_answers) == 12
    with session_factory() as session:
        assert store.trainable_label_ids(session, run_id=study.run_id, kind="rating") == first_answers
        assert store.load_rating_labels(session, run_id=study.run_id).label_ids == first_answers
        assert store.trainable_label_stats(session, run_id=study.run_id)[0] == 12
    set_repeats(session_factory, study.experiment_id, 0.5, train=True)
    with session_factory() as session:
        assert store.trainable_label_ids(session, run_id=study.run_id, kind="rating") == everything
        assert store.load_rating_labels(session, run_id=study.run_id).label_ids == everything


def test_preference_repeats_count_ties_and_cant_tell_apart(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = make_study(
        session_factory, condition=PreferenceCondition(), segment=real_segment, clip=real_clip, n_queries=16
    )
    set_repeats(session_factory, study.experiment_id, 0.5)
    cycle = [0.0, 1.0, 0.5, None]
    first: dict[int, Answer] = {}
    pairs: list[tuple[Answer, Answer]] = []

    def answer(query: Query) -> dict:
        if query.repeat_of_query_id is None:
            first[query.id] = cycle[query.id % 4]
            return {"preference": first[query.id]}
        again = first[query.repeat_of_query_id] if len(pairs) % 2 == 0 else 1.0
        pairs.append((first[query.repeat_of_query_id], again))
        return {"preference": again}

    label_all(client, session_factory, study.token, answer)
    assert len(pairs) >= 4
    with session_factory() as session:
        (mine,) = [r for r in repeats.consistency_rows(session, experiment_id=study.experiment_id) if r.repeats_shown]
    assert mine.agreement == retest_agreement("preference", pairs)
    assert mine.agreement.kappa is None and mine.agreement.decisive is not None


def test_an_undone_repeat_is_served_again_and_its_new_answer_counts(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip, n=8, share=0.5)
    for _ in range(20):
        served = client.get(f"/api/participant/{study.token}/next").json()
        query = query_of(session_factory, served["query_id"])
        label_id = uuid.uuid4().hex
        client.post(f"/api/participant/{study.token}/labels", json={"id": label_id, "query_id": query.id, "rating": 3})
        if query.repeat_of_query_id is not None:
            break
    else:
        raise AssertionError("no repeat was served")
    assert client.delete(f"/api/participant/{study.token}/labels/{label_id}").status_code == 200
    assert client.get(f"/api/participant/{study.token}/next").json()["query_id"] == query.id
    client.post(f"/api/participant/{study.token}/labels", json={"id": uuid.uuid4().hex, "query_id": query.id, "rating": 0})
    with session_factory() as session:
        (mine,) = [r for r in repeats.consistency_rows(session, experiment_id=study.experiment_id) if r.repeats_shown]
    assert mine.agreement.pairs == 1 and mine.agreement.agreement == 0.0  # 3 then 0: the answer that stands


def test_the_repeat_share_is_an_experiment_setting(session_factory: sessionmaker[Session]) -> None:
    assert forms.parse_experiment_form(experiment_form(repeat_share="0.1", repeats_train="on")).repeat_share == 0.1
    parsed = forms.parse_experiment_form(experiment_form())
    assert parsed.repeat_share == 0.0 and parsed.repeats_train is False
    with pytest.raises(forms.FormErrors) as refused:
        forms.parse_experiment_form(experiment_form(repeat_share="0.9"))
    assert "repeat_share" in refused.value.errors


def test_the_dashboard_page_shows_each_raters_consistency(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData,
    real_clip: EncodedClip,
) -> None:
    study = rating_study(session_factory, real_segment, real_clip, n=10, share=0.5)
    label_all(researcher_client, session_factory, study.token, lambda q: {"rating": 1})
    with session_factory() as session:
        (mine,) = [r for r in repeats.consistency_rows(session, experiment_id=study.experiment_id) if r.repeats_shown]
    page = researcher_client.get(f"/experiments/{study.experiment_id}/dashboard").text
    assert ">Consistency</th>" in page
    # Always class 1: every repeat the same, but no spread to tell it from chance.
    assert f'<span data-key="a-{mine.assignment_id}-consistency">κ – · 100% same</span>' in page
    assert f'<span data-key="a-{mine.assignment_id}-repeats">{mine.agreement.pairs}</span>' in page
    page = researcher_client.get(f"/experiments/{study.experiment_id}").text
    assert "50 % of each participant's queries re-show a clip" in page and "only the first answer trains" in page
