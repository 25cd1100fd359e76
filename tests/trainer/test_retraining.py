"""The Retrainer both a live run and a dataset run retrain their reward ensemble with: a round
only when the labels changed, in the background on a copy, swapped in when the caller asks."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np
import pytest
import torch
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.models import Label, Participant, utcnow
from run_settings.run import RunConfig
from run_settings.sections import RewardModelConfig
from tests.conftest import Study
from trainer import retraining
from trainer.rl.reward_model import RewardEnsemble

SMALL = RewardModelConfig(n_members=2, hidden_size=16, n_hidden_layers=1, batch_size=8, epochs=3)
OBS, ACT = 17, 6  # HalfCheetah, the conftest study's segment


def config(**changes: object) -> RunConfig:
    base: dict[str, object] = dict(
        env_id="HalfCheetah-v5", env_kwargs={}, feedback_kind="rating", n_classes=4, segment_steps=30,
        total_steps=10_000, retrain_every=2, reward=SMALL,
    )  # fmt: skip
    return RunConfig(**{**base, **changes})  # type: ignore[arg-type]


def label(session_factory: sessionmaker[Session], study: Study, n: int, rating: int) -> int:
    """Participant one's rating of the study's query `n`, as the service stores it; its id."""
    with session_factory() as session:
        participant = session.scalars(select(Participant).where(Participant.token == study.token)).one()
        row = Label(client_id=f"label-{n}", query_id=study.query_ids[n], participant_id=participant.id,
                    run_id=study.run_id, rating=rating)  # fmt: skip
        session.add(row)
        session.commit()
        return row.id


def weights(ensemble: RewardEnsemble) -> list[torch.Tensor]:
    return [p.detach().clone() for p in ensemble.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.fixture
def retrainer(study: Study) -> Iterator[retraining.Retrainer]:
    made = retraining.Retrainer(
        RewardEnsemble(OBS, ACT, SMALL, seed=0), run_id=study.run_id, config=config(), rng=np.random.default_rng(0)
    )
    yield made
    made.close()


@pytest.fixture
def held(monkeypatch: pytest.MonkeyPatch) -> threading.Event:
    """Rounds wait for this before they train: a test decides when one is still running."""
    release = threading.Event()
    real = retraining.train_round

    def waiting(*args: object, **kwargs: object) -> retraining.Retrained:
        assert release.wait(60)
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(retraining, "train_round", waiting)
    return release


def test_a_round_starts_only_when_the_labels_changed(
    session_factory: sessionmaker[Session], study: Study, retrainer: retraining.Retrainer
) -> None:
    with session_factory() as session:
        assert not retrainer.due(session) and not retrainer.start(session)  # no label yet
    first = [label(session_factory, study, 0, 0), label(session_factory, study, 1, 3)]
    with session_factory() as session:
        assert retrainer.due(session)  # retrain_every 2
        assert retrainer.start(session)
        assert retrainer.busy and not retrainer.due(session) and not retrainer.start(session)  # one at a time
    done = retrainer.finish(wait=True)
    assert done is not None and done.report.n_labels == 2
    assert retrainer.trained_label_ids == tuple(first) and retrainer.labelled is done.labels
    with session_factory() as session:
        assert not retrainer.busy and not retrainer.start(session)  # trained on these already
    with session_factory() as session:  # an undo changes the labels too
        session.execute(update(Label).where(Label.id == first[1]).values(undone_at=utcnow()))
        session.commit()
        assert retrainer.start(session)
    done = retrainer.finish(wait=True)
    assert done is not None and retrainer.trained_label_ids == (first[0],)


def test_a_resumed_run_starts_from_the_ids_its_checkpoint_was_trained_on(
    session_factory: sessionmaker[Session], study: Study
) -> None:
    ids = (label(session_factory, study, 0, 0), label(session_factory, study, 1, 3))
    resumed = retraining.Retrainer(
        RewardEnsemble(OBS, ACT, SMALL, seed=0), run_id=study.run_id, config=config(), rng=np.random.default_rng(0),
        trained_label_ids=ids,
    )
    try:
        with session_factory() as session:
            assert not resumed.due(session) and not resumed.start(session)
        label(session_factory, study, 2, 1)
        with session_factory() as session:
            assert resumed.start(session)
        done = resumed.finish(wait=True)
        assert done is not None and done.report.n_labels == 3
    finally:
        resumed.close()


def test_finish_without_waiting_swaps_the_new_ensemble_in_only_once_trained(
    session_factory: sessionmaker[Session], study: Study, retrainer: retraining.Retrainer, held: threading.Event
) -> None:
    label(session_factory, study, 0, 0)
    label(session_factory, study, 1, 3)
    before = retrainer.ensemble
    weights_before = weights(before)
    assert retrainer.finish(wait=False) is None  # none under way
    with session_factory() as session:
        assert retrainer.start(session)
    assert retrainer.finish(wait=False) is None and retrainer.busy
    assert retrainer.ensemble is before and retrainer.trained_label_ids == ()
    held.set()
    done = retrainer.finish(wait=True)
    assert done is not None and retrainer.ensemble is done.ensemble is not before
    assert not same(weights(retrainer.ensemble), weights_before)
    # What the caller was using meanwhile (rewards, query picks) was never trained: a copy was.
    assert same(weights(before), weights_before)


def test_a_round_not_waited_for_is_swapped_in_at_a_later_look(
    session_factory: sessionmaker[Session], study: Study, retrainer: retraining.Retrainer
) -> None:
    label(session_factory, study, 0, 2)
    with session_factory() as session:
        assert retrainer.start(session)
    done = None
    for _ in range(600):  # as the loops do: a look each rollout end, or each poll
        done = retrainer.finish(wait=False)
        if done is not None:
            break
        threading.Event().wait(0.1)
    assert done is not None and retrainer.ensemble is done.ensemble and not retrainer.busy


def test_a_skipped_start_draws_nothing_so_rounds_repeat(
    session_factory: sessionmaker[Session], study: Study, retrainer: retraining.Retrainer
) -> None:
    twin = retraining.Retrainer(
        RewardEnsemble(OBS, ACT, SMALL, seed=0), run_id=study.run_id, config=config(), rng=np.random.default_rng(0)
    )
    try:
        with session_factory() as session:
            assert not retrainer.start(session)  # nothing to train on yet
        label(session_factory, study, 0, 0)
        label(session_factory, study, 1, 3)
        with session_factory() as session:
            assert retrainer.start(session) and twin.start(session)
        assert retrainer.finish(wait=True) is not None and twin.finish(wait=True) is not None
        assert same(weights(retrainer.ensemble), weights(twin.ensemble))
    finally:
        twin.close()


def test_close_with_a_round_in_flight_returns_and_swaps_nothing_in(
    session_factory: sessionmaker[Session], study: Study, held: threading.Event
) -> None:
    label(session_factory, study, 0, 0)
    retrainer = retraining.Retrainer(
        RewardEnsemble(OBS, ACT, SMALL, seed=0), run_id=study.run_id, config=config(), rng=np.random.default_rng(0)
    )
    before = retrainer.ensemble
    with session_factory() as session:
        assert retrainer.start(session)
    closing = threading.Thread(target=retrainer.close)
    closing.start()
    held.set()  # the round in flight ends; close waits for it, and no other starts
    closing.join(60)
    assert not closing.is_alive()
    assert retrainer.ensemble is before and retrainer.trained_label_ids == ()
