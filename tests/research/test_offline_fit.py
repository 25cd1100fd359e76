"""The offline fit of an exported study: a real study labelled through the web API by scripted
raters, exported as a dataset, fitted, and its report checked against the database."""

from __future__ import annotations

import json
import re
import sys
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow
import pyarrow.compute as pc
import pyarrow.parquet as parquet
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.db import make_engine, make_session_factory
from app.experiments.records import assign, create_participant, create_run
from app.export.feedback_dataset import write_dataset
from app.main import create_app
from app.migrate import upgrade
from app.models import Experiment, Label, Query, utcnow
from app.settings import Settings
from app.vocabulary import given
from research import offline_fit
from research.offline_fit import ConditionFit, FitError, FitReport, fit, format_report, main
from research.participant_client import ParticipantClient, new_client_id
from research.teachers import (
    PreferenceNoise,
    PreferenceTeacher,
    RatingRange,
    RatingTeacher,
    ScriptedRater,
    label_through_api,
)
from tests.conftest import CLASSES, add_rating_queries, record_segment
from trainer import store
from run_settings.sections import RewardModelConfig
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData

pytestmark = pytest.mark.slow

# 100 segments of random behaviour, 30 steps each: 100 ratings, and the same segments paired
# into 50 preferences. A fifth held out is 20 ratings and 10 pairs, and the study takes seconds.
# Measured over the fit's seeds 0–5 on this study: held-out Spearman 0.36–0.87 for the ratings,
# 0.14–0.79 for the preferences (one training round stops after 2 or 3 epochs there, at the
# trainer's target accuracy); at seed 0, which the tests use, 0.79 and 0.79.
N_SEGMENTS = 100
STEPS = 30
# Random HalfCheetah behaviour earns −1.1 to +0.3 a step (measured over these segments), where
# the teachers' default range (±5.8) would put nearly all in two classes: this one spreads them
# over four.
RANGE = RatingRange(-0.8, 0.4)
# "Equally good" when a pair's per-step means are this close: 5 of these 50 pairs.
EQUAL_WITHIN = 0.05


@dataclass(frozen=True)
class Study:
    dataset: Path
    session_factory: sessionmaker[Session]
    rating_run: int
    preference_run: int


def _add_pair(session: Session, run_id: int, a: SegmentData, b: SegmentData, clip: EncodedClip) -> None:
    """A preference query on two different segments (conftest's helper shows one segment twice)."""
    clips = [store.save_clip(session, segment_id=store.save_segment(session, run_id=run_id, segment=s).id, clip=clip).id
             for s in (a, b)]  # fmt: skip
    store.enqueue_query(session, run_id=run_id, kind="preference", clip_a_id=clips[0], clip_b_id=clips[1], score=0.0)


def _add_unserved_label(session: Session, *, run_id: int, participant_id: int, segment: SegmentData,
                        clip: EncodedClip, **marks: object) -> None:  # fmt: skip
    """A label the open flow cannot give (practice, an attention check's answer), written as the
    service writes one."""
    (query_id,) = add_rating_queries(session, run_id=run_id, segment=segment, clip=clip, n=1)
    query = session.get(Query, query_id)
    assert query is not None
    query.status = "answered"
    now = utcnow()
    session.add(Label(client_id=f"direct-{query_id}", query_id=query_id, participant_id=participant_id, run_id=run_id,
                      rating=1, shown_at=now - timedelta(seconds=2), answered_at=now, **marks))  # fmt: skip
    session.commit()


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread() -> Iterator[None]:
    """The fits on one thread: on a busy machine two wait on each other (a fit took 3× as long)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory, real_clip: EncodedClip) -> Iterator[Study]:
    """A rating-4 and a preference condition, each labelled through the participant API by a
    scripted rater who answers by the true return; besides, a label undone, a skip, a "can't
    tell", a practice label and an attention check's answer, none of them labels given for real.
    Exported."""
    root = tmp_path_factory.mktemp("offline-fit")
    settings = Settings(database_url=f"sqlite:///{root / 'rbrl.db'}", data_dir=root / "data")
    upgrade(settings.database_url)
    engine = make_engine(settings.database_url)
    factory = make_session_factory(engine)
    segments = [record_segment(seed=seed, steps=STEPS) for seed in range(N_SEGMENTS)]
    with factory() as session:
        conditions = [RatingCondition(n_classes=4, class_labels=tuple(CLASSES)), PreferenceCondition()]
        experiment = Experiment(
            name="offline fit", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions(conditions),
            flow="open", segment_seconds=1.5, total_steps=10_000,
        )  # fmt: skip
        session.add(experiment)
        session.flush()
        runs = [create_run(session, experiment=experiment, condition=c) for c in conditions]
        # The rating run: a rater, and a second participant who takes one back and skips one.
        people = [create_participant(session, experiment=experiment) for _ in range(3)]
        for person, run in zip(people, [runs[0], runs[0], runs[1]]):
            assign(session, participant=person, run=run, position=0, started_at=utcnow())
        tokens, ids = [p.token for p in people], [p.id for p in people]
        for segment in segments:
            add_rating_queries(session, run_id=runs[0].id, segment=segment, clip=real_clip, n=1)
        for a, b in zip(segments[0::2], segments[1::2]):
            _add_pair(session, runs[1].id, a, b, real_clip)
        session.commit()
        run_ids = [r.id for r in runs]
        experiment_id = experiment.id

    app = create_app(settings)
    with TestClient(app) as client:
        with ParticipantClient(f"/p/{tokens[1]}", http=client) as other:
            other.start()
            query = other.next()
            assert query is not None
            assert other.label(query, 2).stored
            assert other.undo().undone
            query = other.next()
            assert query is not None
            assert other.label(query, None).stored  # a skip
        rng = np.random.default_rng(0)
        rated = label_through_api(f"/p/{tokens[0]}", factory, RatingTeacher(RANGE), rng=rng, http=client)
        assert rated.stopped == "queue_empty" and rated.labels >= N_SEGMENTS - 2
        with ParticipantClient(f"/p/{tokens[2]}", http=client) as comparer:
            comparer.start()
            query = comparer.next()
            assert query is not None
            # "Can't tell": a preference sent as null (the client's label() has no such answer).
            body = {"id": new_client_id(), "query_id": query.query_id, "preference": None}
            assert client.post(f"{comparer.api}/labels", json=body).status_code == 201
        preferences = ScriptedRater(preference=PreferenceTeacher(PreferenceNoise(equal_within=EQUAL_WITHIN)))
        compared = label_through_api(f"/p/{tokens[2]}", factory, preferences, rng=rng, http=client)
        assert compared.stopped == "queue_empty" and compared.labels == N_SEGMENTS // 2 - 1
    app.state.engine.dispose()
    with factory() as session:
        _add_unserved_label(session, run_id=run_ids[0], participant_id=ids[0], segment=segments[0], clip=real_clip,
                            practice=True)  # fmt: skip
        _add_unserved_label(session, run_id=run_ids[0], participant_id=ids[0], segment=segments[1], clip=real_clip,
                            attention_check=True)  # fmt: skip
        write_dataset(session, experiment_id=experiment_id, out=root / "dataset")
    yield Study(root / "dataset", factory, rating_run=run_ids[0], preference_run=run_ids[1])
    engine.dispose()


@pytest.fixture(scope="module")
def report(study: Study) -> FitReport:
    return fit(study.dataset)


def _condition(report: FitReport, name: str) -> ConditionFit:
    (found,) = [c for c in report.conditions if c.condition == name]
    return found


def _real_labels(study: Study, run_id: int) -> dict[int, float]:
    """The database's labels given for real (app.vocabulary.given) with an answer: id -> answer."""
    with study.session_factory() as session:
        rows = session.execute(
            select(Label.id, Label.rating, Label.preference).where(Label.run_id == run_id, *given())
        ).all()
    return {i: (rating if rating is not None else preference) for i, rating, preference in rows
            if rating is not None or preference is not None}  # fmt: skip


def test_the_fit_uses_the_labels_given_for_real_and_holds_a_fifth_out(study: Study, report: FitReport) -> None:
    assert [c.condition for c in report.conditions] == ["rating-4", "preference"]
    for c, run_id in ((_condition(report, "rating-4"), study.rating_run),
                      (_condition(report, "preference"), study.preference_run)):  # fmt: skip
        real = _real_labels(study, run_id)
        assert sorted(c.label_ids) == sorted(real) and c.labels == len(real)
        assert c.held_out == round(0.2 * len(real)) and c.train == len(real) - c.held_out
        assert set(c.held_out_label_ids) < set(c.label_ids)
    rating = _condition(report, "rating-4")
    # The four labels that are not given for real are in the dataset, and left out.
    assert rating.left_out == {"undone": 1, "practice": 1, "attention check": 1, "skipped": 1}
    assert rating.rows == rating.labels + 4
    assert _condition(report, "preference").left_out == {"can't tell": 1}


def test_the_per_class_counts_are_the_held_out_labels(study: Study, report: FitReport) -> None:
    rating = _condition(report, "rating-4")
    real = _real_labels(study, study.rating_run)
    given_counts = Counter(int(real[i]) for i in rating.held_out_label_ids)
    assert [c.given for c in rating.classes] == [given_counts[k] for k in range(4)]
    assert [c.name for c in rating.classes] == list(CLASSES)
    assert sum(c.predicted for c in rating.classes) == rating.held_out == rating.judged
    for c in rating.classes:
        assert c.correct <= min(c.given, c.predicted)
        assert c.accuracy == (c.correct / c.given if c.given else None)
    assert rating.correct == sum(c.correct for c in rating.classes)
    assert rating.accuracy == pytest.approx(rating.correct / rating.held_out)
    # Preferences: "equally good" answers are not judged, and counted.
    preference = _condition(report, "preference")
    real = _real_labels(study, study.preference_run)
    ties = sum(real[i] == 0.5 for i in preference.held_out_label_ids)  # maybe none: see the command-line test
    assert preference.equal_left_out == ties and preference.judged == preference.held_out - ties
    assert preference.accuracy is not None and preference.correct == round(preference.accuracy * preference.judged)


def test_a_rater_by_true_return_gives_a_positive_held_out_spearman(report: FitReport) -> None:
    rating, preference = _condition(report, "rating-4"), _condition(report, "preference")
    # Each held-out label's segments once: 20 ratings, 10 pairs of two.
    assert (rating.spearman_segments, preference.spearman_segments) == (20, 20)
    assert rating.spearman is not None and rating.spearman > 0.3
    assert preference.spearman is not None and preference.spearman > 0.0


def _rewritten(study: Study, out: Path, change: Callable[[Any], Any]) -> Path:
    """A copy of the dataset's feedback.parquet with `change(table)` applied."""
    out.mkdir()
    table = parquet.read_table(study.dataset / "feedback.parquet")
    parquet.write_table(change(table), out / "feedback.parquet")
    return out


def test_the_fit_follows_the_labels_reversed_ratings_rank_backwards(study: Study, tmp_path: Path) -> None:
    """The control of the test above: the same segments rated the other way round."""
    def reverse(table: Any) -> Any:
        return table.set_column(table.schema.get_field_index("rating"), "rating", pc.subtract(3, table["rating"]))

    reversed_fit = _condition(fit(_rewritten(study, tmp_path / "reversed", reverse), condition="rating-4"), "rating-4")
    assert reversed_fit.spearman is not None and reversed_fit.spearman < -0.3


def test_no_true_returns_is_said(study: Study, tmp_path: Path) -> None:
    def blank(table: Any) -> Any:
        for name in ("true_return_a", "true_return_b"):
            column = pyarrow.nulls(table.num_rows, pyarrow.float64())
            table = table.set_column(table.schema.get_field_index(name), name, column)
        return table

    report = fit(_rewritten(study, tmp_path / "blank", blank), condition="preference")
    (c,) = report.conditions
    assert c.spearman is None and c.spearman_segments == 0
    assert "no true returns" in format_report(report)


def _cells(line: str) -> list[tuple[int, int]]:
    """Where each cell of a table line starts and ends (cells are two or more spaces apart)."""
    return [m.span() for m in re.finditer(r"\S+(?: \S+)*", line)]


def test_the_command_line_prints_the_report_as_an_aligned_table(
    study: Study, report: FitReport, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    calls = []

    def fitted(dataset_dir: Path, **options: object) -> FitReport:
        calls.append((dataset_dir, options))
        return report

    monkeypatch.setattr(offline_fit, "fit", fitted)
    assert main([str(study.dataset)]) == 0
    assert calls == [(study.dataset, {"condition": None, "held_out": 0.2, "seed": 0, "reward": RewardModelConfig()})]
    text = capsys.readouterr().out
    assert text.strip() == format_report(report)
    lines = text.splitlines()
    header, rating_line, preference_line = lines[2:5]
    assert rating_line.startswith("rating-4 ") and preference_line.startswith("preference ")
    # The first column flush left, the others right: each cell ends where its header does.
    columns = _cells(header)
    assert len(columns) == 8
    for line in (rating_line, preference_line):
        cells = _cells(line)
        assert len(cells) == 8 and cells[0][0] == 0
        assert [end for _, end in cells[1:]] == [end for _, end in columns[1:]]
    rating, preference = _condition(report, "rating-4"), _condition(report, "preference")
    assert rating_line[slice(*_cells(rating_line)[4])] == f"{rating.spearman:.3f} (20 segments)"
    assert rating_line[slice(*_cells(rating_line)[5])] == f"{rating.accuracy:.2f} ({rating.correct} of 20)"
    assert preference_line[slice(*_cells(preference_line)[5])] == (
        f"{preference.accuracy:.2f} ({preference.correct} of {preference.judged})"
    )
    assert "rating-4: 4 rows left out (1 undone, 1 practice, 1 attention check, 1 skipped)" in lines
    assert "preference: 1 row left out (1 can't tell)" in lines
    per_class = lines[lines.index("rating-4, held-out labels per class:") + 1 :]
    assert [line.split()[:2] for line in per_class[1:]] == [["0", "very"], ["1", "bad"], ["2", "good"], ["3", "very"]]
    assert [int(line.split()[-4]) for line in per_class[1:]] == [c.given for c in rating.classes]


def test_the_command_line_fits_with_other_options_as_text_and_json(
    study: Study, report: FitReport, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [str(study.dataset), "--condition", "preference", "--seed", "1", "--held-out", "0.3"]
    assert main([*argv, "--json"]) == 0
    body = json.loads(capsys.readouterr().out)
    assert (body["seed"], body["held_out_share"], body["reward"]["epochs"]) == (1, 0.3, 50)
    (c,) = body["conditions"]
    assert c["condition"] == "preference" and c["labels"] == 49
    assert c["held_out"] == len(c["held_out_label_ids"]) == 15  # 0.3 × 49, rounded
    # Another seed, another split.
    assert set(c["held_out_label_ids"]) != set(_condition(report, "preference").held_out_label_ids)
    # "Equally good" answers held out are not judged, and counted.
    real = _real_labels(study, study.preference_run)
    ties = sum(real[i] == 0.5 for i in c["held_out_label_ids"])
    assert ties >= 1 and c["equal_left_out"] == ties and c["judged"] == 15 - ties
    assert main(argv) == 0
    (line,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("preference ")]
    assert f"{c['accuracy']:.2f} ({c['correct']} of {c['judged']}), {ties} equal left out" in line


def _error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    return captured.err


def test_a_folder_without_feedback_parquet(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert f"{tmp_path} has no feedback.parquet" in _error([str(tmp_path)], capsys)
    (tmp_path / "feedback.parquet").write_text("not parquet")
    assert "cannot read" in _error([str(tmp_path)], capsys)


def test_an_unknown_condition_lists_the_ones_there_are(study: Study, capsys: pytest.CaptureFixture[str]) -> None:
    err = _error([str(study.dataset), "--condition", "rating-2"], capsys)
    assert "has no condition rating-2; it has rating-4, preference" in err


def test_too_few_labels_to_hold_any_out(study: Study, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Two preferences only: a fifth of two is none.
    def two(table: Any) -> Any:
        answered = pc.and_(pc.equal(table["condition"], "preference"), pc.is_valid(table["preference"]))
        return table.filter(answered).slice(0, 2)

    few = _rewritten(study, tmp_path / "few", two)
    err = _error([str(few)], capsys)
    assert "preference has 2 labels given for real: too few to hold 20% out" in err
    with pytest.raises(FitError, match="too few"):
        fit(study.dataset, condition="rating-4", held_out=0.001)
    with pytest.raises(SystemExit) as exit_info:
        main([str(study.dataset), "--held-out", "1"])
    assert exit_info.value.code == 2


def test_without_pyarrow_it_says_what_to_install(
    study: Study, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)  # `import` of it now raises ImportError
    assert "pip install 'rbrl-studio[datasets]'" in _error([str(study.dataset)], capsys)
