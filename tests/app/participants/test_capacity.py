"""Capacity: which runs people need now, which workers are alive, who waits for clips; as the
dashboard and `python -m app status` show it."""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.dashboard import service as dashboard
from app.experiments.records import assign, create_participant, create_run
from app.models import Experiment, Participant, utcnow
from app.participants import capacity, flow
from tests.conftest import add_rating_queries
from trainer import heartbeat


def _open_study(session_factory: sessionmaker[Session], real_segment, real_clip, *, n: int, with_clips: int) -> tuple[int, list[str], list[int]]:
    """An open-flow experiment with `n` participants, each on a run of their own, all arrived;
    the first `with_clips` runs have a clip queued. Returns the experiment, the codes and runs."""
    condition = RatingCondition(n_classes=2)
    with session_factory() as session:
        experiment = Experiment(name="cap", env_id="HalfCheetah-v5", env_kwargs={}, flow="open",
                                conditions=dump_conditions([condition]))  # fmt: skip
        session.add(experiment)
        session.flush()
        codes, runs = [], []
        for i in range(n):
            run = create_run(session, experiment=experiment, condition=condition)
            participant = create_participant(session, experiment=experiment)
            assign(session, participant=participant, run=run, position=0)
            if i < with_clips:
                add_rating_queries(session, run_id=run.id, segment=real_segment, clip=real_clip, n=1)
            session.commit()
            flow.start(session, participant=session.get(Participant, participant.id), now=utcnow())
            codes.append(participant.code)
            runs.append(run.id)
        return experiment.id, codes, runs


def test_participants_without_clips_wait_and_the_researcher_is_warned(
    session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    experiment_id, codes, runs = _open_study(session_factory, real_segment, real_clip, n=3, with_clips=1)
    now = utcnow()
    with session_factory() as session:
        c = capacity.capacity(session, now=now, experiment_id=experiment_id)
        assert (c.alive, c.training, [p.participant_code for p in c.labelling]) == (0, [], codes)
        assert [p.participant_code for p in c.waiting] == codes[1:]
        assert c.warning == "2 participants wait for clips: no trainer worker is alive (start one: python -m trainer)"

        # A live worker trains the first run; a second one stopped beating a minute ago.
        from trainer import store

        store.claim_run(session, worker_id="w1", lease_s=60)
        heartbeat.beat(session, worker_id="w1", run_id=runs[0], beat_s=5, now=now)
        heartbeat.beat(session, worker_id="dead", run_id=runs[1], beat_s=5, now=now - timedelta(minutes=1))
        c = capacity.capacity(session, now=now, experiment_id=experiment_id)
        assert [(w.worker_id, w.alive, w.run_id) for w in c.workers] == [("w1", True, runs[0]), ("dead", False, None)]
        assert (c.alive, c.training) == (1, [runs[0]])
        assert c.warning == (
            f"2 participants wait for clips: runs {runs[1]}, {runs[2]} not being trained (1 worker alive, all busy)"
        )

        board = dashboard.build(session, experiment_id=experiment_id, now=now)
        summary = dashboard.summary(board)
        assert summary["capacity"]["waiting"] == codes[1:]
        assert summary["fields"]["workers-alive"] == "1" and summary["fields"]["waiting"] == "2"
        assert summary["fields"]["capacity-warning"] == c.warning


def test_nobody_waits_while_each_has_a_clip(session_factory: sessionmaker[Session], real_segment, real_clip) -> None:
    experiment_id, codes, _ = _open_study(session_factory, real_segment, real_clip, n=2, with_clips=2)
    with session_factory() as session:
        c = capacity.capacity(session, now=utcnow(), experiment_id=experiment_id)
        assert (len(c.labelling), c.waiting, c.warning) == (2, [], None)


def test_a_participants_current_condition_comes_before_their_next_and_later_ones(
    session_factory: sessionmaker[Session],
) -> None:
    conditions = [RatingCondition(n_classes=2), PreferenceCondition()]
    with session_factory() as session:
        experiment = Experiment(name="s", env_id="HalfCheetah-v5", env_kwargs={}, flow="study", practice_queries=0,
                                condition_minutes=10, questionnaire_after_condition="nasa_tlx",
                                conditions=dump_conditions(conditions))  # fmt: skip
        session.add(experiment)
        session.flush()
        runs = [create_run(session, experiment=experiment, condition=c) for c in conditions]
        participant = create_participant(session, experiment=experiment)
        for position, run in enumerate(runs):
            assign(session, participant=participant, run=run, position=position)
        session.commit()
        now = utcnow()
        flow.start(session, participant=participant, now=now)  # on the consent page
        needs = capacity.run_needs(session, now=now, experiment_id=experiment.id)
        assert {r: n.need for r, n in needs.items()} == {runs[0].id: capacity.NEED_NEXT, runs[1].id: capacity.NEED_LATER}

        stages = flow.stages_of(session, participant)
        first = next(s.index for s in stages if s.kind == "condition")
        flow.enter_stage(session, participant=participant, index=first, now=now)
        needs = capacity.run_needs(session, now=now, experiment_id=experiment.id)
        assert {r: n.need for r, n in needs.items()} == {runs[0].id: capacity.NEED_NOW, runs[1].id: capacity.NEED_LATER}

        flow.enter_stage(session, participant=participant, index=first + 1, now=now)  # its questionnaire
        needs = capacity.run_needs(session, now=now, experiment_id=experiment.id)
        assert {r: n.need for r, n in needs.items()} == {runs[1].id: capacity.NEED_NEXT}

        # A participant who declined consent needs nothing.
        participant.declined_at = now
        session.commit()
        assert capacity.run_needs(session, now=now, experiment_id=experiment.id) == {}
