"""The learning benchmark in --quick mode writes a well-formed CSV, PNG and markdown section
(no timing assertions: what the numbers are goes in docs/benchmarks.md, not in tests)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from benchmarks.learning import analysis, cli, grid, report, results


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("learning")
    markdown = out / "benchmarks.md"
    # Another section of the file must survive the rewrite untouched.
    markdown.write_text("# Benchmarks\n\n## Clip pipeline\n\nkept as it is\n")
    assert cli.main(["--quick", "--jobs", "1", "--out", str(out), "--markdown", str(markdown)]) == 0
    return out


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), list(reader)


LEARNED = ("preference", f"rating-{grid.QUICK_SIZE.classes[0]}")


@pytest.mark.slow
def test_runs_csv_has_the_header_and_rows_per_condition(quick: Path) -> None:
    header, rows = read_csv(quick / "learning-runs.csv")
    assert header == list(results.RUN_FIELDS)
    size = grid.QUICK_SIZE
    rollout = grid.QUICK_PPO["n_steps"]
    by_condition: dict[str, list[dict[str, str]]] = {}
    for row in rows:
        by_condition.setdefault(row["condition"], []).append(row)
    assert set(by_condition) == {"true-reward", *LEARNED}
    for condition, runs in by_condition.items():
        steps = [int(r["env_steps"]) for r in runs]
        assert steps == [rollout * (i + 1) for i in range(size.steps // rollout)], condition
        assert all(r["env"] == "HalfCheetah-v5" and r["seed"] == "0" for r in runs)
        # Ground truth: at least one rollout saw episodes end, with a finite true return.
        returns = [float(r["true_return"]) for r in runs if int(r["episodes"]) > 0]
        assert returns and all(math.isfinite(x) for x in returns)
        labels = [int(r["labels_used"]) for r in runs]
        if condition == "true-reward":
            assert set(labels) == {0}
            continue
        assert labels == sorted(labels) and 0 < labels[-1] <= size.label_budget
        assert int(runs[-1]["queries_asked"]) == size.label_budget
        assert all(0.0 <= float(r["reward_accuracy"]) <= 1.0 for r in runs if r["reward_accuracy"])


@pytest.mark.slow
def test_rounds_csv_records_every_retraining(quick: Path) -> None:
    header, rows = read_csv(quick / "learning-rounds.csv")
    assert header == list(results.ROUND_FIELDS)
    for condition in LEARNED:
        rounds = [r for r in rows if r["condition"] == condition]
        assert len(rounds) >= 2
        totals = [int(r["labels_total"]) for r in rounds]
        assert totals == sorted(totals) and totals[-1] <= grid.QUICK_SIZE.label_budget
        counts = [int(c) for c in rounds[-1]["class_counts"].split()]
        assert sum(counts) == totals[-1]
    assert not [r for r in rows if r["condition"] == "true-reward"]


@pytest.mark.slow
def test_reward_model_quality_is_reported(quick: Path) -> None:
    # Spearman of predicted vs true returns over unlabelled candidates, after each retraining
    # (that it exceeds 0.5 after a few rounds is checked in tests/research/test_synthetic.py).
    _, rows = read_csv(quick / "learning-rounds.csv")
    assert rows and all(0.0 <= float(r["reward_accuracy"]) <= 1.0 for r in rows)
    assert all(-1.0 <= float(r["reward_spearman"]) <= 1.0 for r in rows if r["reward_spearman"])
    assert any(r["reward_spearman"] for r in rows)


@pytest.mark.slow
def test_a_second_run_with_merge_keeps_finished_runs(quick: Path) -> None:
    before = (quick / "learning-runs.csv").read_text()
    args = ["--quick", "--jobs", "1", "--out", str(quick), "--no-markdown", "--merge"]
    assert cli.main(args) == 0
    assert (quick / "learning-runs.csv").read_text() == before


@pytest.mark.slow
def test_png_is_a_real_image(quick: Path) -> None:
    image = iio.imread(quick / "learning-HalfCheetah-v5.png")
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 200
    assert np.asarray(image).std() > 0  # not blank


@pytest.mark.slow
def test_markdown_section_replaces_only_its_own_part(quick: Path) -> None:
    text = (quick / "benchmarks.md").read_text()
    assert "## Clip pipeline\n\nkept as it is\n" in text
    assert text.count(report.SECTION_START) == 1 and text.count(report.SECTION_END) == 1
    assert text.index("## Learning") < text.index(report.SECTION_START)
    body = text[text.index(report.SECTION_START) : text.index(report.SECTION_END)]
    assert "python -m benchmarks.learning --quick" in body
    table = [line for line in body.splitlines() if line.startswith("|")]
    assert table[0].startswith("| condition |") and len(table) == 2 + 3  # header, rule, 3 conditions
    assert all(line.count("|") == table[0].count("|") for line in table)
    assert "nan" not in body.lower()
    assert "![HalfCheetah-v5 learning curves](learning-HalfCheetah-v5.png)" in body
    assert "### HalfCheetah-v5\n\nEnv steps per run: 3,072.\n" in body  # the quick size's steps
    (machine,) = [line for line in body.splitlines() if line.startswith("- Machine: ")]
    assert "1 job(s) in parallel" in machine
    # A replot keeps the notes written between the notes markers and the Machine line (the
    # machine that replots did not run them), and the section stays single.
    notes = f"{report.NOTES_START}\nmy notes\n{report.NOTES_END}"
    edited = text.replace(f"{report.NOTES_START}\n\n{report.NOTES_END}", notes)
    (quick / "benchmarks.md").write_text(edited.replace(machine, "- Machine: the one that ran them"))
    assert cli.main(["--replot", "--quick", "--out", str(quick), "--markdown", str(quick / "benchmarks.md")]) == 0
    again = (quick / "benchmarks.md").read_text()
    assert "my notes" in again and again.count("## Learning") == 1 and "kept as it is" in again
    assert "- Machine: the one that ran them\n" in again and machine not in again


def _ended_at(condition: str, seed: int, final: float) -> dict:
    """A run whose untrained policy returned −100 and whose last episode returned `final`."""
    rows = [
        {"env_steps": 2048, "true_return": -100.0, "episodes": 1, "labels_used": 0, "queries_asked": 0,
         "reward_accuracy": math.nan, "reward_spearman": math.nan, "wall_s": 1.0},
        {"env_steps": 4096, "true_return": final, "episodes": 1, "labels_used": 10, "queries_asked": 10,
         "reward_accuracy": 0.9, "reward_spearman": 0.8, "wall_s": 2.0},
    ]
    return {"env": "E", "condition": condition, "seed": seed, "rows": rows, "wall_s": 2.0}


def test_summary_final_return_and_ceiling_fraction() -> None:
    rows = [
        {"env_steps": 2048, "true_return": -100.0, "episodes": 2},
        {"env_steps": 4096, "true_return": math.nan, "episodes": 0},
        {"env_steps": 6144, "true_return": 50.0, "episodes": 1},
        {"env_steps": 8192, "true_return": 80.0, "episodes": 3},
    ]
    # Episode-weighted over the last rollouts with episodes that hold 2 episodes: the last one
    # already holds 3.
    assert analysis.final_return(rows, 2) == pytest.approx(80.0)
    # 4 episodes: the last two rollouts with episodes, (50·1 + 80·3) / 4.
    assert analysis.final_return(rows, 4) == pytest.approx(72.5)
    # 8 envs end 8 episodes together, 1 env one at a time: 10 episodes are the same window.
    one_env = [{"env_steps": 1024 * i, "true_return": float(i), "episodes": 1} for i in range(1, 21)]
    eight_envs = [{"env_steps": 8192 * i, "true_return": float(8 * i), "episodes": 8} for i in range(1, 4)]
    assert analysis.final_return(one_env, 10) == pytest.approx(np.mean(range(11, 21)))
    assert analysis.final_return(eight_envs, 10) == pytest.approx((16 * 8 + 24 * 8) / 16)
    assert analysis.final_return(rows, 100) == pytest.approx((-100 * 2 + 50 + 240) / 6)  # all there are

    runs = [_ended_at("true-reward", 0, 300.0), _ended_at("true-reward", 1, 500.0), _ended_at("rating-2", 0, 100.0),
            _ended_at("rating-2", 1, 300.0)]
    summary = {s["condition"]: s for s in analysis.summarize(runs, episodes=1)}
    assert summary["true-reward"]["final_mean"] == pytest.approx(400.0)
    assert summary["true-reward"]["final_se"] == pytest.approx(100.0)  # std 141.4 / √2
    assert summary["rating-2"]["fraction"] == pytest.approx(0.5)
    # Start −100 (first rollouts): (200 − (−100)) / (400 − (−100)).
    assert summary["rating-2"]["normalized"] == pytest.approx(0.6)
    assert [s["condition"] for s in analysis.summarize(runs, episodes=1)] == ["rating-2", "true-reward"]


def test_the_claim_is_answered_from_the_runs_with_each_half_and_its_noise() -> None:
    finals = {
        "true-reward": (400.0, 500.0, 600.0), "rating-2": (300.0, 350.0, 400.0), "rating-4": (100.0, 150.0, 200.0),
        "preference": (500.0, 520.0, 540.0), "rating-6+pool_size=2000": (900.0,),  # an option: not a candidate
    }
    runs = [_ended_at(c, seed, f) for c, values in finals.items() for seed, f in enumerate(values)]
    claim = analysis.learning_claim(analysis.summarize(runs, episodes=1), "E")
    assert claim is not None and claim.best == "rating-2" and claim.best_seeds == 3
    # From the start of −100 to the ceiling's 500: (400, 450, 500) / 600 per seed.
    assert claim.normalized == pytest.approx(0.75)
    assert claim.normalized_se == pytest.approx(np.std([400 / 600, 450 / 600, 500 / 600], ddof=1) / math.sqrt(3))
    assert claim.reaches_bar
    assert claim.difference == pytest.approx(350.0 - 520.0)
    assert claim.difference_se == pytest.approx(math.hypot(50 / math.sqrt(3), 20 / math.sqrt(3)))
    assert claim.at_least_preference is False and claim.over_seeds
    text = report.claim_text(claim)
    assert "RbRL n=2 (3 seeds), normalized 0.75 ± 0.05: **met**" in text
    assert "RbRL n=2 − PbRL = -170 ± 31 (beyond two standard errors): **not met**" in text
    assert "answered over seeds" in text and "Not answered" not in text

    # One seed of PbRL: each half still has its figure, but the claim is not answered over seeds.
    few = [r for r in runs if r["condition"] != "preference" or r["seed"] == 0]
    claim = analysis.learning_claim(analysis.summarize(few, episodes=1), "E")
    assert claim is not None and claim.at_least_preference is False and not claim.over_seeds
    text = report.claim_text(claim)
    assert "RbRL n=2 − PbRL = -150 (no standard error: a side has one seed): **not met**" in text
    assert "Not answered over seeds yet" in text
    # A ceiling that did not learn is no yardstick: no claim is made.
    flat = [_ended_at("true-reward", 0, -100.0), _ended_at("true-reward", 1, -99.0), _ended_at("rating-2", 0, 50.0)]
    assert analysis.learning_claim(analysis.summarize(flat, episodes=1), "E") is None


def test_one_class_rounds_count_each_rounds_new_labels_and_the_goal_is_stated() -> None:
    # class_counts are cumulative: the new labels of a round are the difference from the last.
    rounds = ["0 10", "1 19", "6 24", "6 24", "16 24"]  # new: 0/10, 1/9, 5/5, none, 10/0
    run = {**_ended_at("rating-2", 0, 1.0), "rounds": [{"class_counts": c} for c in rounds]}
    # 10 of 10 and 9 of 10 are ≥ 90 % one class, 5/5 is not, the round without new labels is no round.
    assert analysis.one_class_rounds(run) == (3, 4)
    other = {**run, "seed": 1, "rounds": [{"class_counts": "5 5"}]}
    summary = analysis.summarize([run, other, _ended_at("true-reward", 0, 2.0)], episodes=1)
    assert next(s for s in summary if s["condition"] == "rating-2")["one_class_rounds"] == (3, 5)
    assert report.class_spread_text(summary, "E") == (
        "**Class spread** (at most 25% of the rating rounds put 90% or more of their new labels in one class): "
        "3 of 5 rounds (60%): **not met**."
    )
    assert report.class_spread_text([s for s in summary if s["condition"] == "true-reward"], "E") is None


def test_a_run_option_adds_rating_conditions_with_that_worker_setting(tmp_path: Path) -> None:
    args = cli.parse_args(["--envs", "HalfCheetah-v5", "--seeds", "1", "--classes", "4", "6",
                                "--run-option", "pool_size=2000"])  # fmt: skip
    configs = grid.build_configs(cli.size_from_args(args), terminate=False, run_options=args.run_option)
    changed = {grid.condition_of(c): c for c in configs if c.run}
    assert sorted(changed) == ["rating-4+pool_size=2000", "rating-6+pool_size=2000"]
    assert all(c.run == {"pool_size": 2000} and c.feedback == "rating" for c in changed.values())
    # Its own folder beside the plain condition's, so both resume on their own.
    plain = next(c for c in configs if grid.condition_of(c) == "rating-6")
    assert grid.run_dir(tmp_path, plain) != grid.run_dir(tmp_path, changed["rating-6+pool_size=2000"])
    assert grid.condition_label("rating-6+pool_size=2000") == "RbRL n=6 (pool_size=2000)"


def test_an_unknown_run_option_is_refused_with_the_fields_it_takes() -> None:
    args = cli.parse_args(["--run-option", "learning_rate=1"])
    with pytest.raises(SystemExit, match="pool_size"):
        grid.build_configs(cli.size_from_args(args), terminate=False, run_options=args.run_option)


def test_a_scale_window_adds_rating_conditions_whose_rater_follows_what_it_saw() -> None:
    args = cli.parse_args(["--envs", "HalfCheetah-v5", "--seeds", "1", "--classes", "6", "--scale-window", "200"])
    configs = grid.build_configs(cli.size_from_args(args), terminate=False, scale_windows=args.scale_window)
    changed = [c for c in configs if c.rating_noise.scale_window is not None]
    assert [grid.condition_of(c) for c in changed] == ["rating-6+scale_window=200"]
    assert changed[0].rater().rating is not None and changed[0].rater().rating.noise.scale_window == 200


def test_a_query_selection_adds_rating_conditions_that_select_so() -> None:
    args = cli.parse_args(["--envs", "Hopper-v5", "--seeds", "1", "--classes", "3", "--query-selection", "balanced"])
    configs = grid.build_configs(cli.size_from_args(args), terminate=False, query_selections=args.query_selection)
    changed = [c for c in configs if c.query_selection == "balanced"]
    assert [grid.condition_of(c) for c in changed] == ["rating-3+query_selection=balanced"]
    assert {grid.condition_of(c) for c in configs} >= {"rating-3", "preference", "true-reward"}


def test_two_sets_of_runs_are_compared_at_the_same_steps(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    def run(condition: str, seed: int, returns: list[float], *, every: int = 1000) -> dict:
        rows = [{"env_steps": every * (i + 1), "true_return": r, "episodes": 1} for i, r in enumerate(returns)]
        return {"env": "E", "condition": condition, "seed": seed, "rows": rows, "wall_s": 1.0}

    # Before: runs twice as long; only their first 3,000 steps count. After: runs of 3,000 steps.
    before = [run("true-reward", s, [0.0, 10.0 + s, 20.0 + s, 900.0, 900.0]) for s in range(3)]
    after = [run("true-reward", s, [0.0, 12.0 + s, 22.0 + s]) for s in range(3)]
    after += [run("rating-2", 0, [0.0, 1.0, 2.0])]  # in one set only: left out
    after += [run("preference", 0, [0.0, 1.0])]  # too short to have reached the steps
    rows = analysis.compare_at_steps(before, after, steps=3000, episodes=2)
    assert [r["condition"] for r in rows] == ["true-reward"]
    (row,) = rows
    # Each run's final is the mean of its last two episodes: 15 + s before, 17 + s after.
    assert row["before"] == pytest.approx(16.0) and row["after"] == pytest.approx(18.0)
    assert row["difference"] == pytest.approx(2.0)
    se = np.std([15.0, 16.0, 17.0], ddof=1) / math.sqrt(3)
    assert row["difference_se"] == pytest.approx(math.sqrt(2) * se)
    assert row["within_noise"] is False  # 2.0 against 2 × 0.82
    assert "| E | PPO, true reward | 16 ± 1 | 3 | 18 ± 1 | 3 | 2 ± 1 | no |" in report.comparison_table(rows, steps=3000)

    # From the command line, the runs before in two files joined by a comma.
    for name, runs in (("before-0", before[:1]), ("before-12", before[1:]), ("after", after)):
        results.write_rows(tmp_path / name / "learning-runs.csv",
                            ({"env": r["env"], "condition": r["condition"], "seed": r["seed"], **row,
                              "true_return_last100": math.nan, "labels_used": 0, "queries_asked": 0,
                              "reward_accuracy": math.nan, "reward_spearman": math.nan, "wall_s": 1.0}
                             for r in runs for row in r["rows"]), results.RUN_FIELDS)
    files = [str(tmp_path / name / "learning-runs.csv") for name in ("before-0", "before-12", "after")]
    files = [f"{files[0]},{files[1]}", files[2]]
    assert cli.main(["--compare", *files, "--steps", "3000"]) == 0
    # (the default window, 10 episodes, takes all three of each run: means 10.7 and 12.0)
    assert "| E | PPO, true reward | 11 ± 0 | 3 | 12 ± 0 | 3 | 1 ± 1 | no |" in capsys.readouterr().out
    assert cli.main(["--compare", *files, "--steps", "9000"]) == 1
    assert "no condition is in both files" in capsys.readouterr().out


@pytest.mark.slow
def test_partial_writes_what_the_run_folders_hold(quick: Path, tmp_path: Path) -> None:
    # The quick runs finished: their folders hold the rows the benchmark wrote, nothing trains.
    args = ["--quick", "--partial", "--work", str(quick / "runs"), "--out", str(tmp_path)]
    assert cli.main(args) == 0
    for name in ("learning-runs.csv", "learning-rounds.csv"):
        written = (tmp_path / name).read_text().splitlines()
        assert written[0] == (quick / name).read_text().splitlines()[0]
        assert sorted(written[1:]) == sorted((quick / name).read_text().splitlines()[1:])
    assert cli.main(["--quick", "--partial", "--work", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "learning-runs.csv").read_text().splitlines()[1:] == []


def _csv_run(condition: str, seed: int, returns: list[float]) -> list[dict]:
    return [{"env": "E", "condition": condition, "seed": seed, "env_steps": 1000 * (i + 1), "true_return": r,
             "episodes": 1, "true_return_last100": math.nan, "labels_used": 0, "queries_asked": 0,
             "reward_accuracy": math.nan, "reward_spearman": math.nan, "wall_s": 1.0}
            for i, r in enumerate(returns)]


def _csv_rounds(condition: str, seed: int, counts: str) -> list[dict]:
    return [{"env": "E", "condition": condition, "seed": seed, "env_steps": 1000, "labels_total": 10,
             "reward_loss": 0.5, "reward_accuracy": 0.9, "reward_spearman": 0.8, "class_counts": counts,
             "train_s": 0.1}]


def _write_set(folder: Path, runs: list[list[dict]], rounds: list[list[dict]]) -> None:
    results.write_rows(folder / "learning-runs.csv", (row for run in runs for row in run), results.RUN_FIELDS)
    results.write_rows(folder / "learning-rounds.csv", (row for r in rounds for row in r), results.ROUND_FIELDS)


def test_take_replaces_a_rerun_and_keeps_the_old_rows_apart(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, new, retire = tmp_path / "docs", tmp_path / "rerun", tmp_path / "docs" / "diagnostics" / "old"
    _write_set(out, [_csv_run("true-reward", 0, [0.0, 5.0]), _csv_run("rating-2", 0, [0.0, 1.0]),
                     _csv_run("rating-2", 1, [0.0, 2.0])],
               [_csv_rounds("rating-2", 0, "7 3"), _csv_rounds("rating-2", 1, "6 4")])
    _write_set(new, [_csv_run("rating-2", 0, [0.0, 3.0]), _csv_run("rating-6", 0, [0.0, 4.0])],
               [_csv_rounds("rating-2", 0, "5 5"), _csv_rounds("rating-6", 0, "1 1 1 1 1 5")])
    before = (out / "learning-runs.csv").read_text()

    # Replacing a run without saying where its old rows go is refused and changes nothing.
    with pytest.raises(SystemExit, match="would replace runs already in .*RbRL n=2 seed 0"):
        cli.main(["--take", str(new), "--out", str(out), "--no-markdown"])
    assert (out / "learning-runs.csv").read_text() == before and not retire.parent.exists()

    assert cli.main(["--take", str(new), "--retire", str(retire), "--out", str(out), "--no-markdown"]) == 0
    runs = {(r["condition"], r["seed"]): r["rows"] for r in results.read_runs(out / "learning-runs.csv")}
    assert sorted(runs) == [("rating-2", 0), ("rating-2", 1), ("rating-6", 0), ("true-reward", 0)]
    assert [row["true_return"] for row in runs[("rating-2", 0)]] == [0.0, 3.0]  # the rerun, not both
    assert [row["true_return"] for row in runs[("rating-2", 1)]] == [0.0, 2.0]  # untouched
    rounds = results.read_csv_rows(out / "learning-rounds.csv")
    assert sorted((r["condition"], r["seed"], r["class_counts"]) for r in rounds) == [
        ("rating-2", "0", "5 5"), ("rating-2", "1", "6 4"), ("rating-6", "0", "1 1 1 1 1 5")]
    # The replaced run's rows, exactly as they were, in the retired files.
    old_runs = results.read_runs(tmp_path / "docs" / "diagnostics" / "old-runs.csv")
    assert [(r["condition"], r["seed"], [row["true_return"] for row in r["rows"]]) for r in old_runs] == [
        ("rating-2", 0, [0.0, 1.0])]
    old_rounds = results.read_csv_rows(tmp_path / "docs" / "diagnostics" / "old-rounds.csv")
    assert [r["class_counts"] for r in old_rounds] == ["7 3"]
    assert (out / "learning-E.png").exists()  # rebuilt as --replot does

    # Taking the folder again once it has grown: the runs already taken stay as they are (no
    # --retire needed, nothing retired), the new one goes in.
    taken_csv = (out / "learning-runs.csv").read_text()
    _write_set(new, [_csv_run("rating-2", 0, [0.0, 3.0]), _csv_run("rating-6", 0, [0.0, 4.0]),
                     _csv_run("rating-6", 1, [0.0, 6.0])],
               [_csv_rounds("rating-2", 0, "5 5"), _csv_rounds("rating-6", 0, "1 1 1 1 1 5")])
    assert cli.main(["--take", str(new), "--out", str(out), "--no-markdown"]) == 0
    assert "already there, as it is: E RbRL n=2 seed 0" in capsys.readouterr().out
    runs = {(r["condition"], r["seed"]): r["rows"] for r in results.read_runs(out / "learning-runs.csv")}
    assert sorted(runs) == [("rating-2", 0), ("rating-2", 1), ("rating-6", 0), ("rating-6", 1), ("true-reward", 0)]
    assert (out / "learning-runs.csv").read_text().startswith(taken_csv)  # the old rows untouched, in order
    assert len(results.read_runs(tmp_path / "docs" / "diagnostics" / "old-runs.csv")) == 1


def test_take_of_an_empty_folder_is_refused(tmp_path: Path) -> None:
    _write_set(tmp_path / "empty", [], [])
    with pytest.raises(SystemExit, match="holds no runs"):
        cli.main(["--take", str(tmp_path / "empty"), "--out", str(tmp_path / "out"), "--no-markdown"])
