"""A rating's classes are its labels: the run's, the condition's, the trainer's and the shown
count all come from app.models.class_count. Migration 0011 drops the stored counts."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions, parse_conditions, shown_conditions
from app.experiments.records import create_run
from app.migrate import alembic_config, upgrade
from app.models import Experiment, Run, class_count
from run_settings.run import run_config_from_experiment

LABELS = ["awful", "poor", "fine"]


def test_a_runs_count_is_its_labels_for_every_reader(session_factory: sessionmaker[Session]) -> None:
    conditions = [RatingCondition(class_labels=tuple(LABELS)), PreferenceCondition()]
    with session_factory() as session:
        experiment = Experiment(name="e", env_id="Hopper-v5", conditions=dump_conditions(conditions), total_steps=10)
        session.add(experiment)
        session.flush()
        rating, preference = (create_run(session, experiment=experiment, condition=c) for c in conditions)
        session.commit()
        session.expire_all()
        assert (rating.n_classes, rating.class_labels) == (3, LABELS)
        assert (preference.n_classes, preference.class_labels) == (None, [])
        config = run_config_from_experiment(experiment, rating, segment_steps=10, data_dir=Path("/tmp"))
        assert config.n_classes == 3
        # Stored: the labels only; shown (API, dataset card): their count beside them.
        assert experiment.conditions == [{"kind": "rating", "class_labels": LABELS}, {"kind": "preference"}]
        assert shown_conditions(experiment.conditions)[0] == {"kind": "rating", "class_labels": LABELS, "n_classes": 3}
        assert [c.name for c in parse_conditions(experiment.conditions)] == ["rating-3", "preference"]


def test_a_count_alone_takes_the_default_labels_and_beside_labels_must_count_them() -> None:
    assert RatingCondition(n_classes=2).class_labels == ("bad", "good")
    assert RatingCondition(n_classes=7).class_labels == tuple(f"class {i}" for i in range(1, 8))
    assert class_count("rating", ["a", "b"]) == 2 and class_count("preference", []) is None
    for bad, message in [
        ({"n_classes": 3, "class_labels": ["a", "b"]}, "3 classes need 3 labels, got 2"),
        ({"n_classes": 1}, "n_classes must be a whole number from 2 to 10"),
        ({"n_classes": True}, "n_classes must be a whole number"),
        ({"class_labels": ["a"]}, "a rating needs 2 to 10 class labels, got 1"),
    ]:
        with pytest.raises(ValueError, match=message):
            parse_conditions([{"kind": "rating", **bad}])


# --- migration 0011 ----------------------------------------------------------------------------------

_T = datetime(2024, 5, 1, 10, 0)
_EXPERIMENT = dict(env_id="Hopper-v5", env_kwargs={}, instructions="", total_steps=10, queue_size=1, retrain_every=1,
                   query_selection="uniform", flow="open", condition_minutes=1, break_minutes=1, practice_queries=0,
                   ground_truth_meaningful=True, trainer_config={}, created_at=_T, archived=False)  # fmt: skip
_RUN = dict(experiment_id=1, status="queued", env_steps=0, total_steps=10, seed=0, created_at=_T)
_OLD_CONDITIONS = [{"kind": "rating", "n_classes": 3, "class_labels": LABELS}, {"kind": "preference"}]


def _tables(url: str) -> tuple[sa.Engine, sa.Table, sa.Table]:
    meta = sa.MetaData()
    engine = sa.create_engine(url)
    meta.reflect(engine, only=["experiment", "run"])
    return engine, meta.tables["experiment"], meta.tables["run"]


def test_migration_0011_counts_classes_from_labels_and_downgrades(unmigrated_database_url: str) -> None:
    from alembic import command

    url = unmigrated_database_url
    upgrade(url, "0010")
    engine, experiment, run = _tables(url)
    with engine.begin() as db:
        db.execute(experiment.insert().values(id=1, name="e", conditions=_OLD_CONDITIONS, **_EXPERIMENT))
        db.execute(run.insert(), [dict(_RUN, id=1, feedback_kind="rating", n_classes=3, class_labels=LABELS),
                                  dict(_RUN, id=2, feedback_kind="preference", n_classes=None, class_labels=[])])  # fmt: skip
        # Rows that refer to the runs (foreign keys are on, in SQLite too): the column goes, they stay.
        meta = sa.MetaData()
        meta.reflect(db, only=["participant", "assignment"])
        db.execute(meta.tables["participant"].insert().values(id=1, token="t", code="C", experiment_id=1, stage_index=0,
                                                              created_at=_T))  # fmt: skip
        db.execute(meta.tables["assignment"].insert(), [dict(id=i, participant_id=1, run_id=i, position=i - 1, paused_s=0.0,
                                                             pauses=0) for i in (1, 2)])  # fmt: skip
    upgrade(url)
    with engine.connect() as db:
        assert "n_classes" not in {c["name"] for c in sa.inspect(db).get_columns("run")}
        assert db.execute(sa.select(experiment.c.conditions)).scalar_one() == [
            {"kind": "rating", "class_labels": LABELS}, {"kind": "preference"},
        ]
    with sessionmaker(engine)() as session:  # what the app reads of them now
        assert {r.id: r.n_classes for r in session.scalars(sa.select(Run))} == {1: 3, 2: None}
    command.downgrade(alembic_config(url), "0010")
    engine.dispose()
    engine, experiment, run = _tables(url)
    with engine.connect() as db:
        assert dict(db.execute(sa.select(run.c.id, run.c.n_classes)).all()) == {1: 3, 2: None}
        assert db.execute(sa.select(experiment.c.conditions)).scalar_one() == _OLD_CONDITIONS
        assert db.execute(sa.text("SELECT count(*) FROM assignment")).scalar_one() == 2
    engine.dispose()
    upgrade(url)  # and up again


def test_migration_0011_refuses_counts_that_disagree_with_their_labels(unmigrated_database_url: str) -> None:
    url = unmigrated_database_url
    upgrade(url, "0010")
    engine, experiment, run = _tables(url)
    wrong_condition = [{"kind": "rating", "n_classes": 4, "class_labels": LABELS}]
    with engine.begin() as db:
        db.execute(experiment.insert().values(id=1, name="e", conditions=wrong_condition, **_EXPERIMENT))
        db.execute(run.insert().values(id=7, feedback_kind="rating", n_classes=2, class_labels=LABELS, **_RUN))
    with pytest.raises(RuntimeError, match=r"run 7 \(rating: n_classes 2, 3 labels\); experiment 1 condition 0"):
        upgrade(url)
    with engine.connect() as db:  # nothing changed: the count is still there to put right
        assert db.execute(sa.select(run.c.n_classes)).scalar_one() == 2
        assert db.execute(sa.select(experiment.c.conditions)).scalar_one() == wrong_condition
    engine.dispose()
