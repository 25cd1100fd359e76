"""`python -m benchmarks.learning`: run, resume, rebuild or compare the learning benchmark (the package's
docstring says how)."""

from __future__ import annotations

import trainer  # noqa: F401  (sets MUJOCO_GL before anything loads mujoco)

import argparse
import dataclasses
import os
import shlex
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.learning.analysis import compare_at_steps, final_return, summarize
from benchmarks.learning.grid import (
    DEFAULT_ENVS,
    DEFAULT_SIZE,
    QUICK_SIZE,
    RUN_OPTIONS,
    Size,
    build_configs,
    condition_label,
    condition_of,
    read_partial,
    run_all,
    run_dir,
)
from benchmarks.learning.plots import plot
from benchmarks.learning.report import (
    comparison_table,
    existing_commands,
    existing_machine_line,
    existing_notes,
    machine_info,
    machine_line,
    markdown_section,
    update_markdown,
)
from benchmarks.learning.results import (
    ROUND_FIELDS,
    RUN_FIELDS,
    read_csv_rows,
    read_runs,
    run_key,
    take_from,
    write_rows,
)


ROOT = Path(__file__).resolve().parents[2]  # the repository


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.learning", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smoke size: one env, two conditions, one seed")
    p.add_argument("--envs", nargs="+", help=f"default {' '.join(DEFAULT_ENVS)}")
    p.add_argument("--classes", nargs="+", type=int, help="RbRL rating classes n (default 2 3 4 5 6)")
    p.add_argument("--seeds", type=int, help="seeds per condition (default 3)")
    p.add_argument("--seed0", type=int, default=0, help="first seed")
    p.add_argument("--steps", type=int, help="PPO env steps per run")
    p.add_argument("--budget", type=int, help="label budget per run (queries; a pair counts one)")
    p.add_argument("--per-round", type=int, help="queries per feedback round")
    p.add_argument("--feedback-every", type=int, help="env steps between feedback rounds")
    p.add_argument("--first-feedback", type=int, help="env steps before the first round")
    p.add_argument("--via", choices=("store", "http"), default="store",
                   help="the teacher answers through the web app's services in process (default) or its HTTP API")
    p.add_argument("--work", type=Path, help="where each run keeps what resuming needs (default data/learning)")
    p.add_argument("--conditions", nargs="+", metavar="NAME",
                   help="run only these conditions (e.g. true-reward preference rating-4)")
    p.add_argument("--no-preference", action="store_true", help="leave PbRL out")
    p.add_argument("--no-ceiling", action="store_true", help="leave PPO on the true reward out")
    p.add_argument(
        "--reward-option", action="append", default=[], metavar="FIELD=VALUE",
        help="also run every RbRL condition with this RewardModelConfig field changed (repeatable)",
    )
    p.add_argument(
        "--run-option", action="append", default=[], metavar="FIELD=VALUE",
        help=f"also run every RbRL condition with this worker setting changed ({', '.join(RUN_OPTIONS)}; repeatable)",
    )
    p.add_argument(
        "--scale-window", action="append", type=int, default=[], metavar="N",
        help="also run every RbRL condition with a rater whose scale spans the last N segments it rated "
        "(research.teachers.RatingNoise.scale_window; repeatable)",
    )
    p.add_argument(
        "--query-selection", action="append", default=[], metavar="RULE",
        help="also run every RbRL condition with this query selection (e.g. balanced; repeatable)",
    )
    p.add_argument("--terminate", action="store_true", help="keep Walker2d/Hopper's own early termination")
    p.add_argument("--progress-every", type=float, default=60.0, metavar="S",
                   help="print each run in progress (steps, labels, return, time left) every S seconds; 0: never")
    p.add_argument("--jobs", type=int, default=2, help="runs in parallel (default 2, the cores here)")
    p.add_argument("--out", type=Path, help="where the CSVs and PNGs go (default docs/, or data/learning-quick)")
    p.add_argument("--markdown", type=Path, help="file whose Learning section to write (default docs/benchmarks.md)")
    p.add_argument("--no-markdown", action="store_true")
    p.add_argument("--replot", action="store_true", help="rebuild figures and table from --out's learning-runs.csv")
    p.add_argument(
        "--partial", action="store_true",
        help="write what the runs' folders under --work hold so far (runs stopped part-way, or still "
             "going) to --out's CSVs; trains nothing",
    )
    p.add_argument(
        "--compare", nargs=2, metavar=("BEFORE", "AFTER"),
        help="print the final returns at --steps of the conditions both sets of runs hold (e.g. old and new "
             "trainer settings), with their difference; each a learning-runs.csv or several joined by commas; "
             "runs nothing",
    )
    p.add_argument(
        "--merge", action="store_true",
        help="keep the runs already in --out's CSVs and run only those missing (resume, or add conditions)",
    )
    p.add_argument(
        "--take", type=Path, metavar="DIR",
        help="put the runs of DIR's CSVs (another --out, e.g. of runs made elsewhere) into --out's, replacing "
             "any with the same env, condition and seed, then rebuild as --replot does; trains nothing",
    )
    p.add_argument(
        "--retire", type=Path, metavar="PREFIX",
        help="with --take: append the replaced runs' rows to PREFIX-runs.csv and PREFIX-rounds.csv "
             "(e.g. docs/diagnostics/learning-old-defaults); required when --take replaces a run",
    )
    return p.parse_args(argv)


def size_from_args(args: argparse.Namespace) -> Size:
    base = QUICK_SIZE if args.quick else DEFAULT_SIZE
    changes = {
        "envs": tuple(args.envs) if args.envs else None,
        "classes": tuple(args.classes) if args.classes else None,
        "seeds": args.seeds,
        "steps": args.steps,
        "label_budget": args.budget,
        "labels_per_round": args.per_round,
        "feedback_every": args.feedback_every,
        "first_feedback": args.first_feedback,
    }
    size = dataclasses.replace(base, **{k: v for k, v in changes.items() if v is not None})
    if args.no_preference:
        size = dataclasses.replace(size, preference=False)
    if args.no_ceiling:
        size = dataclasses.replace(size, ceiling=False)
    return size


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    size = size_from_args(args)
    out = args.out or (ROOT / "data" / "learning-quick" if args.quick else ROOT / "docs")
    markdown = None if args.no_markdown else (args.markdown or (None if args.quick else ROOT / "docs" / "benchmarks.md"))
    command = "python -m benchmarks.learning" + "".join(
        " " + shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    runs_csv, rounds_csv = out / "learning-runs.csv", out / "learning-rounds.csv"
    loads: list[float] = [os.getloadavg()[0]]
    started = time.perf_counter()
    total_s: float | None = None

    if args.compare:
        before, after = ([run for path in paths.split(",") for run in read_runs(Path(path))] for paths in args.compare)
        rows = compare_at_steps(before, after, steps=size.steps, episodes=size.final_episodes)
        print(comparison_table(rows, steps=size.steps) if rows else "no condition is in both files at these steps")
        return 0 if rows else 1
    previous = existing_commands(markdown)
    rebuilt = args.replot or args.take is not None  # from the CSVs: nothing trains
    if args.take is not None:
        taken = take_from(args.take, out, args.retire)
        for verb, keys in (("replaced", taken.replaced), ("added", taken.added),
                           ("already there, as it is", taken.unchanged)):
            for env, condition, seed in keys:
                print(f"{verb}: {env} {condition_label(condition)} seed {seed}")
        if taken.replaced:
            print(f"the replaced runs' rows appended to {args.retire}-runs.csv and -rounds.csv")
    if rebuilt:
        runs = read_runs(runs_csv)
        rounds = read_csv_rows(rounds_csv) if rounds_csv.exists() else []
        for run in runs:
            run["rounds"] = [r for r in rounds if run_key(r) == run_key(run)]
        commands = previous or [command]
    else:
        from trainer.rl.envs import route_mujoco_warnings

        route_mujoco_warnings()
        configs = build_configs(
            size, terminate=args.terminate, seed0=args.seed0, reward_options=args.reward_option, quick=args.quick,
            via=args.via, run_options=args.run_option, scale_windows=args.scale_window,
            query_selections=args.query_selection,
        )
        if args.conditions:
            configs = [c for c in configs if condition_of(c) in args.conditions]
        work = args.work or (out / "runs" if args.quick else ROOT / "data" / "learning")
        if args.partial:
            partial = read_partial(configs, work)
            write_rows(runs_csv, (row for r in partial for row in r["rows"]), RUN_FIELDS)
            write_rows(rounds_csv, (row for r in partial for row in r["rounds"]), ROUND_FIELDS)
            for r in partial:
                print(f"{r['env']} {r['condition']} seed {r['seed']}: {r['rows'][-1]['env_steps']} steps, "
                      f"{len(r['rounds'])} rounds")
            print(f"wrote {runs_csv} and {rounds_csv}: {len(partial)} runs, as far as they went")
            return 0
        kept: list[dict[str, Any]] = []
        if args.merge and runs_csv.exists():
            kept = read_runs(runs_csv)
            kept_rounds = read_csv_rows(rounds_csv) if rounds_csv.exists() else []
            for run in kept:
                run["rounds"] = [r for r in kept_rounds if run_key(r) == run_key(run)]
            # A run that stopped short resumes from its folder; a finished one is kept.
            kept = [run for run in kept if run["rows"] and run["rows"][-1]["env_steps"] >= size.steps]
            have = {run_key(run) for run in kept}
            configs = [c for c in configs if (c.env_id, condition_of(c), c.seed) not in have]
        print(f"{len(configs)} runs on {args.jobs} job(s), {len(kept)} kept; writing {runs_csv}", flush=True)
        done: list[dict[str, Any]] = list(kept)
        sampling = threading.Event()

        def sample_load() -> None:
            while not sampling.wait(30.0):
                loads.append(os.getloadavg()[0])

        threading.Thread(target=sample_load, daemon=True).start()
        if args.progress_every > 0:
            from benchmarks.progress import watch

            threading.Thread(
                target=watch, daemon=True, name="progress",
                args=(configs, lambda c: run_dir(work, c), lambda c: f"{c.env_id} {condition_of(c)} seed {c.seed}"),
                kwargs=dict(every_s=args.progress_every, stop=sampling, write=lambda line: print(line, flush=True)),
            ).start()

        def on_done(result: dict[str, Any], n_done: int, n_total: int) -> None:
            done.append(result)
            loads.append(os.getloadavg()[0])
            write_rows(runs_csv, (row for r in done for row in r["rows"]), RUN_FIELDS)
            write_rows(rounds_csv, (row for r in done for row in r["rounds"]), ROUND_FIELDS)
            final = final_return(result["rows"], size.final_episodes)
            print(
                f"[{n_done}/{n_total}] {time.perf_counter() - started:7.0f}s {result['env']} {result['condition']} "
                f"seed {result['seed']}: final return {final:.1f}, labels {result['rows'][-1]['labels_used']}, "
                f"{result['wall_s']:.0f}s, load {loads[-1]:.1f}",
                flush=True,
            )

        try:
            runs = kept + run_all(configs, jobs=args.jobs, work=work, on_done=on_done)
        finally:
            sampling.set()
        write_rows(runs_csv, (row for r in runs for row in r["rows"]), RUN_FIELDS)
        write_rows(rounds_csv, (row for r in runs for row in r["rounds"]), ROUND_FIELDS)
        total_s = time.perf_counter() - started
        note = (
            f"# {total_s / 60:.1f} min wall, {len(configs)} runs; load {min(loads):.1f}–{max(loads):.1f} "
            f"(mean {np.mean(loads):.1f})"
        )
        commands = [*(previous if args.merge else []), f"{command}  {note}"]

    bin_steps = max(2048, (size.steps // 12) // 2048 * 2048)
    images = plot(runs, out, bin_steps=bin_steps)
    summary = summarize(runs, episodes=size.final_episodes)
    for s in summary:
        print(
            f"{s['env']:16s} {condition_label(s['condition']):18s} final {s['final_mean']:8.1f} ± {s['final_se']:6.1f}"
            f"  ×ceiling {s['fraction']:.2f}  normalized {s['normalized']:.2f}  labels {s['labels_used']:.0f}"
            f"  acc {s['reward_accuracy']:.2f}  spearman {s['reward_spearman']:.2f}  {s['wall_s']:.0f}s/run"
        )
    if markdown is not None:
        # A rebuild keeps the Machine line: this machine did not run the runs.
        line = (existing_machine_line(markdown) if rebuilt else None) or machine_line(machine_info(), args.jobs)
        section = markdown_section(
            summary, commands=commands, size=size, machine_line=line, images=images, markdown_path=markdown,
            notes=existing_notes(markdown), terminate=args.terminate,
        )
        update_markdown(markdown, section)
        print(f"wrote the Learning section of {markdown}")
    print(f"wrote {runs_csv}, {rounds_csv} and {', '.join(str(p) for p in images)}")
    return 0
