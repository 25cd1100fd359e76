"""A synthetic teacher wired to the worker's own feedback loop, in process and over HTTP."""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from research.synthetic import SyntheticConfig, SyntheticResult, read_run, run_synthetic
from research.teachers import RatingRange

# Tiny and quick; the loop is the worker's, as at the benchmark's size. 512-step rollouts of one
# env (by 512 steps it has cut the ten 50-step segments that five pairs need; 8 envs of 64 steps
# each would have cut one each); HalfCheetah's 1,000-step episodes end about every other rollout.
TINY = dict(
    env_id="HalfCheetah-v5",
    total_steps=3072,
    label_budget=12,
    labels_per_round=5,
    first_feedback_steps=512,
    feedback_every=1024,
    ppo={"preset": "sb3", "n_steps": 512, "batch_size": 256, "n_epochs": 1, "n_envs": 1},
    reward={"hidden_size": 32, "n_hidden_layers": 2, "epochs": 5},
    render={"width": 64, "height": 48, "max_fps": 5.0},
)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def rating_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SyntheticResult]:
    """The same rating run taught in process and through the HTTP API."""
    return {
        via: run_synthetic(
            SyntheticConfig(feedback="rating", n_classes=3, via=via, **TINY), tmp_path_factory.mktemp(via)
        )
        for via in ("store", "http")
    }


@pytest.fixture(scope="module")
def preference_run(tmp_path_factory: pytest.TempPathFactory) -> SyntheticResult:
    return run_synthetic(SyntheticConfig(feedback="preference", **TINY), tmp_path_factory.mktemp("preference"))


@pytest.mark.slow
def test_in_process_and_http_teachers_give_the_same_labels_to_the_same_loop(
    rating_runs: dict[str, SyntheticResult],
) -> None:
    store, http = rating_runs["store"], rating_runs["http"]
    assert store.teacher is not None and http.teacher is not None
    assert store.teacher.answers and store.teacher.answers == http.teacher.answers
    assert [r.class_counts for r in store.rounds] == [r.class_counts for r in http.rounds]
    assert [r.reward_loss for r in store.rounds] == pytest.approx([r.reward_loss for r in http.rounds])


@pytest.mark.slow
def test_the_same_run_repeats_row_for_row(rating_runs: dict[str, SyntheticResult], tmp_path: Path) -> None:
    # The same config run again: every figure but the clock's is the same, though the teacher's
    # thread, the clip process and the learner race each other differently each time.
    again = run_synthetic(SyntheticConfig(feedback="rating", n_classes=3, **TINY), tmp_path)

    def figures(result: SyntheticResult) -> str:
        rows = [{k: v for k, v in asdict(r).items() if k != "wall_s"} for r in result.rows]
        rounds = [{k: v for k, v in asdict(r).items() if k != "train_s"} for r in result.rounds]
        # NaN never equals itself: compare as JSON, where NaN is a word.
        return json.dumps({"rows": rows, "rounds": rounds})

    first = rating_runs["store"]
    assert len(first.rows) == 6 and len(first.rounds) >= 2
    assert figures(again) == figures(first)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["rating", "preference"])
def test_answers_follow_the_schedule_in_env_steps(
    which: str, rating_runs: dict[str, SyntheticResult], preference_run: SyntheticResult
) -> None:
    result = rating_runs["store"] if which == "rating" else preference_run
    config = result.config
    assert [row.env_steps for row in result.rows] == list(range(512, 3072 + 1, 512))
    # The learner waits at each rollout end for what is due, so the answers given by then are
    # exactly the schedule's: 5 at 512 steps, 10 at 1,536, the budget's 12 at 2,560.
    assert [row.queries_asked for row in result.rows] == [config.labels_allowed(row.env_steps) for row in result.rows]
    assert result.queries_asked == 12 and result.teacher is not None and result.teacher.answered == 12


@pytest.mark.slow
@pytest.mark.parametrize("which", ["rating", "preference"])
def test_every_label_reaches_the_reward_model(
    which: str, rating_runs: dict[str, SyntheticResult], preference_run: SyntheticResult
) -> None:
    result = rating_runs["store"] if which == "rating" else preference_run
    totals = [r.labels_total for r in result.rounds]
    assert totals == sorted(totals) and totals[-1] == 12  # the run's end trains on the last ones
    assert sum(result.rounds[-1].class_counts) == 12
    assert all(0.0 <= r.reward_accuracy <= 1.0 and math.isfinite(r.reward_loss) for r in result.rounds)
    # Ground truth is recorded: episodes ended, with finite returns.
    assert any(row.episodes > 0 and math.isfinite(row.true_return) for row in result.rows)


@pytest.mark.slow
def test_a_stopped_run_resumes_where_it_stopped(tmp_path: Path) -> None:
    config = SyntheticConfig(feedback="rating", n_classes=2, **TINY)
    first = _stopped_at(config, tmp_path, 1536)
    assert first.rows[-1].env_steps < config.total_steps
    assert first.teacher is not None
    # What the folder holds of the stopped run reads back without training: its rows and rounds.
    held = read_run(config, tmp_path)
    assert held is not None and same(held.rows, first.rows) and same(held.rounds, first.rounds)
    second = run_synthetic(config, tmp_path)
    steps = [row.env_steps for row in second.rows]
    # A stop ends PPO mid-rollout (at the step it came), so later rollouts end a step or so off
    # the 512 grid; the run still goes to its total and never counts a step twice.
    assert steps == sorted(set(steps)) and config.total_steps <= steps[-1] < config.total_steps + 512
    assert second.teacher is not None
    # Nothing asked twice: the answers before the stop count toward the schedule after it.
    assert first.teacher.answered + second.teacher.answered == 12
    assert second.rounds[-1].labels_total == 12


@pytest.mark.slow
def test_a_run_killed_before_its_first_checkpoint_starts_afresh(tmp_path: Path) -> None:
    config = SyntheticConfig(feedback="rating", n_classes=2, **TINY)
    first = _stopped_at(config, tmp_path, 1536)
    assert first.teacher is not None and 0 < first.teacher.answered < 12
    # As if its process had been killed: labels stored, no checkpoint to resume the policy from.
    with sqlite3.connect(tmp_path / "run.db") as con:
        con.execute("DELETE FROM checkpoint_chunk")
        con.execute("DELETE FROM checkpoint")
    con.close()
    second = run_synthetic(config, tmp_path)
    # A clean run from step 0, its labels on the schedule: none left from the killed one.
    assert [row.env_steps for row in second.rows] == list(range(512, 3072 + 1, 512))
    assert second.teacher is not None and second.teacher.answered == 12
    assert second.rounds[-1].labels_total == 12


def same(a: list, b: list) -> bool:
    """Rows or rounds equal field by field, a missing value (NaN) equal to a missing one."""
    return json.dumps([asdict(x) for x in a]) == json.dumps([asdict(x) for x in b])


def _steps_of_run_1(factory) -> int:  # type: ignore[no-untyped-def]
    from sqlalchemy import select

    from app.models import Run

    with factory() as session:
        return int(session.scalar(select(Run.env_steps).where(Run.id == 1)) or 0)


def _stopped_at(config: SyntheticConfig, folder: Path, steps: int) -> SyntheticResult:
    """The run, stopped once its database says it has made `steps` env steps."""
    stop = threading.Event()
    watcher = threading.Thread(target=_stop_at, args=(folder, steps, stop), daemon=True)
    watcher.start()
    result = run_synthetic(config, folder, stop=stop)
    watcher.join()
    return result


def _stop_at(folder: Path, steps: int, stop: threading.Event) -> None:
    from sqlalchemy.exc import OperationalError

    from app.db import make_engine, make_session_factory

    factory = None
    while not stop.is_set():
        time.sleep(0.1)
        if factory is None and (folder / "run.db").exists():
            factory = make_session_factory(make_engine(f"sqlite:///{folder / 'run.db'}"))
        try:
            if factory is not None and _steps_of_run_1(factory) >= steps:
                stop.set()
        except OperationalError:  # the file is there before its tables (a loaded machine shows it)
            continue


@pytest.mark.slow
def test_true_reward_runs_resume_from_their_folder(tmp_path: Path) -> None:
    short = SyntheticConfig(feedback="true-reward", **{**TINY, "total_steps": 1024})
    first = run_synthetic(short, tmp_path)
    assert [row.env_steps for row in first.rows] == [512, 1024] and first.rounds == []
    held = read_run(short, tmp_path)
    assert held is not None and same(held.rows, first.rows)
    assert read_run(short, tmp_path / "nothing-here") is None
    longer = run_synthetic(SyntheticConfig(feedback="true-reward", **TINY), tmp_path)
    assert [row.env_steps for row in longer.rows] == list(range(512, 3072 + 1, 512))
    # The first two rollouts are read back, not rerun: the same steps at the same times.
    assert [(r.env_steps, r.wall_s) for r in longer.rows[:2]] == [(r.env_steps, r.wall_s) for r in first.rows]
    assert all(row.labels_used == 0 for row in longer.rows)
    # The worker trained it as any run, asking nothing and training no reward model.
    with sqlite3.connect(tmp_path / "run.db") as db:
        assert db.execute("SELECT status, feedback_kind FROM run").fetchall() == [("done", "preference")]
        assert db.execute("SELECT count(*) FROM query").fetchone() == (0,)
        assert db.execute("SELECT count(*) FROM participant").fetchone() == (0,)
        assert {p for (p,) in db.execute("SELECT purpose FROM segment")} == {"final"}  # at 1,024 steps and at 3,072
    db.close()


@pytest.mark.slow
def test_a_true_reward_folder_of_the_driver_before_goes_on_where_it_stopped(tmp_path: Path) -> None:
    from research.synthetic import policy_folder

    short = SyntheticConfig(feedback="true-reward", **{**TINY, "total_steps": 1024})
    first = run_synthetic(short, tmp_path / "new")
    # The folder the driver before left at 1,024 steps: PPO, its statistics and rows.json.
    old = tmp_path / "old"
    old.mkdir()
    (old / "ppo.zip").write_bytes((policy_folder(tmp_path / "new") / "ppo.zip").read_bytes())
    (old / "rows.json").write_text(json.dumps([asdict(r) for r in first.rows]))
    held = read_run(short, old)
    assert held is not None and same(held.rows, first.rows)
    longer = run_synthetic(SyntheticConfig(feedback="true-reward", **TINY), old)
    assert [row.env_steps for row in longer.rows] == list(range(512, 3072 + 1, 512))
    assert same(longer.rows[:2], first.rows)  # brought in, wall times and all, not rerun
    assert not {"ppo.zip", "rows.json"} & {p.name for p in old.iterdir()}  # the database holds them now


@pytest.mark.slow
def test_the_queries_clips_are_rendered_with_the_runs_render_settings(tmp_path: Path) -> None:
    config = SyntheticConfig(feedback="rating", n_classes=2, **{**TINY, "total_steps": 1024, "label_budget": 5})
    result = run_synthetic(config, tmp_path)
    assert result.teacher is not None and result.teacher.answered == 5
    with sqlite3.connect(tmp_path / "run.db") as db:
        clips = db.execute(
            "SELECT purpose, width, height, fps, n_frames FROM clip JOIN segment ON segment.id = clip.segment_id"
        ).fetchall()
    # 64x48 at 5 fps: HalfCheetah's 20 steps a second, every 4th step drawn; the final video
    # (10 s of the finished policy) the same way.
    assert {c for c in clips if c[0] == "query"} == {("query", 64, 48, 5.0, 13)}
    assert len([c for c in clips if c[0] == "query"]) >= 5
    assert {c for c in clips if c[0] == "final"} == {("final", 64, 48, 5.0, 50)}


@pytest.mark.slow
def test_class_balanced_selection_runs_in_the_loop_on_every_label(tmp_path: Path) -> None:
    result = run_synthetic(SyntheticConfig(feedback="rating", n_classes=3, query_selection="balanced", **TINY), tmp_path)
    assert result.queries_asked == 12 and result.rounds[-1].labels_total == 12
    assert sum(result.rounds[-1].class_counts) == 12


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match="n_classes"):
        SyntheticConfig("HalfCheetah-v5", feedback="rating")
    with pytest.raises(ValueError, match="feedback"):
        SyntheticConfig("HalfCheetah-v5", feedback="thumbs")
    with pytest.raises(ValueError, match="via"):
        SyntheticConfig("HalfCheetah-v5", feedback="preference", via="carrier pigeon")
    with pytest.raises(ValueError, match="rating range"):
        SyntheticConfig("CartPole-v1", feedback="rating", n_classes=2).teacher_range()
    # The product's own condition names.
    assert SyntheticConfig("HalfCheetah-v5", feedback="rating", n_classes=5).condition == "rating-5"
    assert SyntheticConfig("HalfCheetah-v5", feedback="preference").condition == "preference"


def test_the_schedule_opens_a_round_at_the_first_step_and_every_interval_up_to_the_budget() -> None:
    config = SyntheticConfig(
        "HalfCheetah-v5", feedback="preference", label_budget=250, labels_per_round=100,
        first_feedback_steps=4096, feedback_every=20_000,
    )
    assert [config.labels_allowed(s) for s in (0, 4095, 4096, 24_095, 24_096, 44_096, 10**6)] == [
        0, 0, 100, 100, 200, 250, 250,
    ]


@pytest.mark.slow
@pytest.mark.parametrize("feedback", ["rating", "preference"])
def test_learned_reward_ranks_unseen_halfcheetah_segments_like_the_true_reward(feedback: str, tmp_path: Path) -> None:
    # After a few rounds, predicted returns of unlabelled candidates correlate with their true
    # returns (the worker's held-out check). Short 5-step segments give many labels in few steps.
    # The classes span what an untrained policy does (the benchmark's range spans up to a
    # trained one, so at this size every rating would be the lowest class).
    config = SyntheticConfig(
        rating_range=RatingRange(lo=-0.8, hi=0.4),
        feedback=feedback,
        n_classes=4 if feedback == "rating" else None,
        **{
            **TINY,
            "segment_steps": 5,
            "total_steps": 4096,
            "label_budget": 320,
            "labels_per_round": 40,
            "first_feedback_steps": 512,
            "feedback_every": 512,
            "run": {"queue_size": 40, "candidates_multiple": 1},
            "reward": {"hidden_size": 64, "n_hidden_layers": 2, "epochs": 30},
        },
    )
    result = run_synthetic(config, tmp_path)
    assert result.rounds[-1].labels_total == 320
    assert result.rounds[-1].reward_spearman > 0.5, [r.reward_spearman for r in result.rounds]
