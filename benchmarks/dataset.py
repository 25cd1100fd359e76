"""The feedback dataset export of a large study: wall time and peak memory, beside the CSV export.

    python -m benchmarks.dataset [--labels 20000] [--small 2000] [--quick] [--write-docs] [--docs docs/datasets.md]

For each size (`--small` and `--labels` labels) a study is built in a fresh SQLite database:
a HalfCheetah-v5 experiment with a `rating-4` and a `preference` condition, half the labels
each, from 100 participants (one per 200 labels, self-enrolled with a platform id), every label
its own query and its own clips and segments (a rating one segment, a preference two), each
segment 50 steps of real random behaviour (observations 17, actions 6, qpos 9, qvel 9; eight
recorded segments, cycled) stored as the trainer stores them. The experiment, its runs and
participants are made by the project's own functions; segments, clips, queries and labels are
bulk inserts (`trainer.store.save_segment` and the participant API are far too slow for 20,000).

Each export then runs in a fresh process of its own (`python -m benchmarks.dataset --child`),
so that its peak memory is its own: `python -m app export dataset`'s `write_dataset`, and as
the baseline the CSV `labels` export of the same study (`iter_csv`, which streams), in the
order CSV, dataset, CSV, dataset, ... (`--repeats`). Memory is the process's peak resident
set (VmHWM) less its resident set once the libraries were loaded, just before the export: what
the export itself added. That figure at the larger size over it at the smaller is near 1 for an
export that streams, and near the ratio of sizes for one that holds the study. The dataset
export's two parts are timed apart (the Parquet file; the Minari dataset, which replays every
segment in the env), each with its own peak (the peak is reset between them through
/proc/self/clear_refs where the kernel allows it).

`--tracemalloc` adds, per size, one more dataset export under tracemalloc (slower, so apart
from the timed runs): the peak of the memory Python and numpy allocated, which leaves out
Arrow's and HDF5's own buffers but also the page cache.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

from benchmarks.common import ROOT, Machine, command_line, fmt, md_table, update_section

DOCS = ROOT / "docs" / "datasets.md"
HEADING = "A large study: measured"
ENV_ID = "HalfCheetah-v5"
SEGMENT_STEPS = 50  # HalfCheetah-v5's dt is 0.05 s: 2.5 s clips
DISTINCT_SEGMENTS = 8
LABELS_PER_PARTICIPANT = 200
CLASSES = ("very bad", "bad", "good", "very good")
INSERT_ROWS = 1000
T0 = datetime(2024, 5, 1, 9, 0, tzinfo=timezone.utc)
QUICK = {"labels": 200, "small": 40}
EXPORTS = ("csv", "dataset")
EXPORT_NAMES = {"csv": "CSV `labels` (baseline)", "dataset": "feedback dataset"}


# --------------------------------------------------------------------------- the study


@dataclass(frozen=True)
class Study:
    url: str
    experiment_id: int
    labels: int
    segments: int
    participants: int
    database_mib: float
    build_s: float


def _segment_rows() -> list[dict[str, Any]]:
    """The recorded segments as the trainer stores them (trainer.store.save_segment's columns)."""
    from app.arrays import array_to_bytes
    from research.harness import record_segment

    rows = []
    for seed in range(DISTINCT_SEGMENTS):
        s = record_segment(ENV_ID, steps=SEGMENT_STEPS, seed=seed)
        rows.append({
            "n_steps": s.n_steps, "observations": array_to_bytes(s.observations), "actions": array_to_bytes(s.actions),
            "qpos": array_to_bytes(s.qpos), "qvel": array_to_bytes(s.qvel), "true_return": s.true_return,
        })  # fmt: skip
    return rows


def _rating(true_return: float) -> int:
    """A scripted rater: the true return per step binned over [-0.8, 0.4]."""
    per_step = true_return / SEGMENT_STEPS
    return min(3, max(0, int((per_step + 0.8) / 0.3)))


def build_study(url: str, n_labels: int, recorded: list[dict[str, Any]]) -> Study:
    """A migrated database at `url` holding one experiment with `n_labels` labels."""
    from sqlalchemy import insert

    from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
    from app.db import make_engine, make_session_factory
    from app.experiments.records import create_participant, create_run
    from app.migrate import upgrade
    from app.models import Clip, EnrolmentLink, Experiment, Label, Query, Segment

    t0 = time.perf_counter()
    upgrade(url)
    engine = make_engine(url)
    n_participants = max(1, -(-n_labels // LABELS_PER_PARTICIPANT))
    try:
        with make_session_factory(engine)() as session:
            rating, preference = RatingCondition(n_classes=4, class_labels=CLASSES), PreferenceCondition()
            experiment = Experiment(
                name=f"dataset benchmark, {n_labels} labels", env_id=ENV_ID, env_kwargs={},
                conditions=dump_conditions([rating, preference]), segment_seconds=SEGMENT_STEPS * 0.05,
                total_steps=1_000_000, instructions="Reward **running forward**.",
            )  # fmt: skip
            session.add(experiment)
            session.flush()
            session.add(EnrolmentLink(experiment_id=experiment.id, slug=f"bench-{experiment.id}",
                                      cap=n_participants, parameters=["PROLIFIC_PID"]))  # fmt: skip
            runs = {kind: create_run(session, experiment=experiment, condition=c)
                    for kind, c in (("rating", rating), ("preference", preference))}  # fmt: skip
            people = []
            for i in range(n_participants):
                participant = create_participant(session, experiment=experiment)
                participant.external_id = f"pid-{i:05d}"
                participant.url_params = {"PROLIFIC_PID": participant.external_id}
                people.append(participant.id)
            session.flush()
            # One segment and one clip per side of each label, ids given here: no round trips.
            segment_id = 0
            for start in range(0, n_labels, INSERT_ROWS):
                segments, clips, queries, labels = [], [], [], []
                for i in range(start, min(start + INSERT_ROWS, n_labels)):
                    kind = "rating" if i % 2 == 0 else "preference"
                    sides = []
                    for _ in range(1 if kind == "rating" else 2):
                        segment_id += 1
                        recorded_row = recorded[segment_id % len(recorded)]
                        at = T0 + timedelta(seconds=segment_id)
                        segments.append({"id": segment_id, "run_id": runs[kind].id, "env_step": 1000 * segment_id,
                                         "purpose": "query", "created_at": at, **recorded_row})  # fmt: skip
                        clips.append({"id": segment_id, "segment_id": segment_id, "video": b"", "mime_type": "video/mp4",
                                      "fps": 20.0, "n_frames": SEGMENT_STEPS, "width": 320, "height": 240,
                                      "created_at": at})  # fmt: skip
                        sides.append((segment_id, recorded_row["true_return"]))
                    shown = T0 + timedelta(seconds=10 * i)
                    queries.append({"id": i + 1, "run_id": runs[kind].id, "kind": kind, "status": "answered",
                                    "clip_a_id": sides[0][0], "clip_b_id": sides[1][0] if len(sides) > 1 else None,
                                    "score": 0.1 * (i % 7), "participant_id": people[i % n_participants],
                                    "created_at": shown, "shown_at": shown})  # fmt: skip
                    answer: dict[str, Any] = {"rating": None, "preference": None, "skipped": False, "cant_tell": False}
                    if i % 41 == 5:
                        answer["skipped"] = True
                    elif i % 53 == 7:
                        answer["cant_tell"] = True
                    elif kind == "rating":
                        answer["rating"] = _rating(sides[0][1])
                    else:
                        a, b = sides[0][1], sides[1][1]
                        answer["preference"] = 0.0 if a > b else 1.0 if b > a else 0.5
                    response_ms = 1500.0 + 37.0 * (i % 50)
                    labels.append({"id": i + 1, "client_id": f"c{i}", "query_id": i + 1,
                                   "participant_id": people[i % n_participants], "run_id": runs[kind].id,
                                   "practice": False, "attention_check": False, "shown_at": shown,
                                   "client_shown_at": shown + timedelta(milliseconds=120),
                                   "answered_at": shown + timedelta(milliseconds=response_ms), "response_ms": response_ms,
                                   "undone_at": shown + timedelta(seconds=5) if i % 97 == 3 else None,
                                   **answer})  # fmt: skip
                session.execute(insert(Segment), segments)
                session.execute(insert(Clip), clips)
                session.execute(insert(Query), queries)
                session.execute(insert(Label), labels)
            session.commit()
            experiment_id = experiment.id
    finally:
        engine.dispose()
    database = Path(url.removeprefix("sqlite:///"))
    size = sum(p.stat().st_size for p in database.parent.glob(database.name + "*"))
    return Study(url, experiment_id, n_labels, segment_id, n_participants, size / 2**20, time.perf_counter() - t0)


# --------------------------------------------------------------------------- one export, in a process of its own


def _status_kib(name: str) -> int | None:
    """VmRSS / VmHWM of this process, in KiB, from /proc/self/status (None where there is none)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(name + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak() -> bool:
    """Set VmHWM back to the current resident set (Linux 4.0+, `5` to clear_refs)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def run_child(args: argparse.Namespace) -> int:
    """One export in this process; its figures as JSON to `args.json`."""
    import resource
    import tracemalloc

    from app.db import make_engine, make_session_factory
    from app.export import feedback_dataset, tables

    if args.child == "dataset":  # everything the export loads, loaded before the figure starts
        import gymnasium  # noqa: F401
        import mujoco  # noqa: F401

        from app.environments import make_env

        feedback_dataset.require_libraries()
        make_env(ENV_ID).close()
    engine = make_engine(args.database)
    out = Path(args.out)
    result: dict[str, Any] = {"export": args.child, "tracemalloc": args.tracemalloc}
    phases: dict[str, dict[str, float]] = {}
    with make_session_factory(engine)() as session:
        session.connection()  # the connection and its pragmas, before the figure starts
        rss_before = _status_kib("VmRSS")
        can_reset = _reset_peak()
        if args.tracemalloc:
            tracemalloc.start()
        c0, t0 = time.process_time(), time.perf_counter()
        if args.child == "csv":
            out.mkdir(parents=True, exist_ok=True)
            with (out / "labels.csv").open("wb") as f:
                for chunk in tables.iter_csv(session, experiment_id=args.experiment, table="labels"):
                    f.write(chunk)
            result["rows"] = sum(1 for _ in (out / "labels.csv").open("rb")) - 1
        else:
            write_minari = feedback_dataset._write_minari

            def timed_minari(*a: Any, **k: Any) -> None:
                # The Parquet file is written; what follows is the Minari dataset.
                phases["parquet"] = _phase_end(t0, rss_before, can_reset)
                start = time.perf_counter()
                write_minari(*a, **k)
                phases["minari"] = _phase_end(start, rss_before, can_reset)

            feedback_dataset._write_minari = timed_minari  # type: ignore[assignment]
            try:
                written = feedback_dataset.write_dataset(session, experiment_id=args.experiment, out=out)
            finally:
                feedback_dataset._write_minari = write_minari  # type: ignore[assignment]
            result["rows"], result["episodes"] = written.labels, written.episodes
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if args.tracemalloc:
            result["traced_peak_mib"] = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
    engine.dispose()
    peak = _status_kib("VmHWM")
    if peak is None or rss_before is None:  # no /proc: the whole process's peak, no growth
        peak, rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, 0
    if phases:
        # With the peak reset between the parts, the whole export's peak is the larger part's.
        peak = max(peak, *(rss_before + p["growth_mib"] * 1024 for p in phases.values()))
    result.update(wall_s=wall, cpu_s=cpu, rss_before_mib=rss_before / 1024, peak_mib=peak / 1024,
                  growth_mib=(peak - rss_before) / 1024, phases=phases, peak_reset=can_reset)  # fmt: skip
    Path(args.json).write_text(json.dumps(result))
    return 0


def _phase_end(start: float, rss_before: int | None, can_reset: bool) -> dict[str, float]:
    peak = _status_kib("VmHWM") or 0
    figures = {"wall_s": time.perf_counter() - start, "growth_mib": (peak - (rss_before or 0)) / 1024}
    if can_reset:
        _reset_peak()
    return figures


def measure(study: Study, export_kind: str, work: Path, *, tracemalloc: bool = False) -> dict[str, Any]:
    """One export of `study` in a fresh process (`--child`); its figures."""
    out = work / f"{export_kind}-{study.labels}-{time.monotonic_ns()}"
    result_file = out.with_suffix(".json")
    argv = ["--child", export_kind, "--database", study.url, "--experiment", str(study.experiment_id),
            "--out", str(out), "--json", str(result_file)] + (["--tracemalloc"] if tracemalloc else [])  # fmt: skip
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": str(ROOT)}
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env.setdefault(name, "1")
    subprocess.run([sys.executable, "-m", "benchmarks.dataset", *argv], check=True, cwd=ROOT, env=env)
    result = json.loads(result_file.read_text())
    result["out"] = str(out)
    result["check"] = check_output(study, export_kind, out)
    return result


def check_output(study: Study, export_kind: str, out: Path) -> str:
    """That the export holds the whole study: every label a row, every segment an episode."""
    if export_kind == "csv":
        rows = sum(1 for _ in (out / "labels.csv").open("rb")) - 1
        return "ok" if rows == study.labels else f"{rows} rows of {study.labels}"
    import h5py
    import pyarrow.parquet as pq

    from app.export import feedback_dataset

    rows = pq.read_metadata(out / feedback_dataset.PARQUET).num_rows
    root = out / feedback_dataset.MINARI_DIR / feedback_dataset.minari_id(study.experiment_id) / "data"
    metadata = json.loads((root / "metadata.json").read_text())
    with h5py.File(root / "main_data.hdf5", "r") as f:
        stored = len(f.keys())
    episodes = metadata["total_episodes"]
    steps = metadata["total_steps"]
    wrong = []
    if rows != study.labels:
        wrong.append(f"{rows} rows of {study.labels}")
    if not episodes == stored == study.segments:
        wrong.append(f"{episodes} episodes ({stored} stored) of {study.segments}")
    if steps != study.segments * SEGMENT_STEPS:
        wrong.append(f"{steps} steps of {study.segments * SEGMENT_STEPS}")
    return "; ".join(wrong) or "ok"


# --------------------------------------------------------------------------- the report


@dataclass
class Report:
    studies: list[Study]
    runs: dict[tuple[int, str], list[dict[str, Any]]] = field(default_factory=dict)
    traced: dict[int, float] = field(default_factory=dict)

    def median(self, labels: int, export_kind: str, key: str, phase: str | None = None) -> float:
        runs = self.runs[(labels, export_kind)]
        return statistics.median(r["phases"][phase][key] if phase else r[key] for r in runs)

    def as_json(self) -> dict[str, Any]:
        return {
            "studies": [s.__dict__ for s in self.studies],
            "runs": [{"labels": n, "export": e, **r} for (n, e), rs in self.runs.items() for r in rs],
            "traced_peak_mib": {str(n): v for n, v in self.traced.items()},
        }


def markdown(report: Report, machine: Machine, command: str, repeats: int) -> str:
    small, large = report.studies[0], report.studies[-1]
    rows = []
    for study in report.studies:
        for kind in EXPORTS:
            runs = report.runs[(study.labels, kind)]
            wall = [r["wall_s"] for r in runs]
            rows.append([
                fmt(study.labels), EXPORT_NAMES[kind], fmt(statistics.median(wall), 1) + (f" (min {fmt(min(wall), 1)})" if len(wall) > 1 else ""),
                fmt(report.median(study.labels, kind, "cpu_s"), 1), fmt(study.labels / statistics.median(wall)),
                fmt(report.median(study.labels, kind, "rss_before_mib")), fmt(report.median(study.labels, kind, "peak_mib")),
                fmt(report.median(study.labels, kind, "growth_mib"), 1),
                ", ".join(sorted({r["check"] for r in runs})),
            ])  # fmt: skip
    table = md_table(["labels", "export", "wall s", "CPU s", "labels/s", "RSS before, MiB", "peak RSS, MiB",
                      "added by the export, MiB", "output"], rows, align="rlrrrrrrl")  # fmt: skip

    def ratio(a: float, b: float) -> str:
        return f"{a / b:.2f}" if b > 0 else "n/a"

    def both(fn: Any) -> list[str]:
        values = [fn(s.labels) for s in (small, large)]
        return [*(f"{v:,.2f}" for v in values), ratio(values[1], values[0])]

    ratios = [
        ["dataset wall ÷ CSV wall", *both(lambda n: report.median(n, "dataset", "wall_s") / report.median(n, "csv", "wall_s"))],
        ["dataset: added memory, MiB", *both(lambda n: report.median(n, "dataset", "growth_mib"))],
        ["  Parquet part: added memory, MiB", *both(lambda n: report.median(n, "dataset", "growth_mib", "parquet"))],
        ["  Minari part: added memory, MiB", *both(lambda n: report.median(n, "dataset", "growth_mib", "minari"))],
        ["CSV (baseline): added memory, MiB", *both(lambda n: report.median(n, "csv", "growth_mib"))],
        ["dataset: wall s", *both(lambda n: report.median(n, "dataset", "wall_s"))],
        ["  Parquet part: wall s", *both(lambda n: report.median(n, "dataset", "wall_s", "parquet"))],
        ["  Minari part: wall s", *both(lambda n: report.median(n, "dataset", "wall_s", "minari"))],
        ["CSV (baseline): wall s", *both(lambda n: report.median(n, "csv", "wall_s"))],
    ]  # fmt: skip
    if report.traced:
        ratios.append(["dataset, under tracemalloc: Python and numpy peak, MiB",
                       *both(lambda n: report.traced[n])])  # fmt: skip
    ratio_table = md_table(["figure", f"{fmt(small.labels)} labels", f"{fmt(large.labels)} labels",
                            f"{fmt(large.labels)} ÷ {fmt(small.labels)}"], ratios)  # fmt: skip
    studies = "; ".join(
        f"{fmt(s.labels)} labels: {fmt(s.segments)} segments, {s.participants} participant{'s' * (s.participants != 1)}, "
        f"a {fmt(s.database_mib)} MiB database, built in {fmt(s.build_s, 1)} s"
        for s in report.studies
    )
    reset = all(r["peak_reset"] for runs in report.runs.values() for r in runs)
    lines = [
        f"What `python -m app export dataset` costs on a study of {fmt(large.labels)} labels, beside the CSV `labels` "
        f"export of the same study, and whether its memory grows with the study: the same at {fmt(small.labels)} labels.",
        "",
        f"Command: `{command}` ({machine.started:%Y-%m-%d %H:%M %Z}); each export in a fresh process, "
        f"{repeats}× per size and export, CSV and dataset in turn.",
        "",
        *machine.lines(),
        "",
        f"The studies (`benchmarks/dataset.py`): {studies}. Half the labels `rating-4`, half `preference`; "
        f"{SEGMENT_STEPS}-step {ENV_ID} segments (observations 17, actions 6, qpos 9, qvel 9), one per side of each label.",
        "",
        table,
        "",
        ratio_table,
        "",
        "*Added memory* is the process's peak resident set (VmHWM) less its resident set once the libraries were "
        "loaded, just before the export. "
        + ("The Parquet and Minari parts each have their own peak (VmHWM reset between them), both over the same "
           "starting point, so the Minari part's includes what the Parquet part left allocated."
           if reset else "The kernel refused to reset VmHWM: the Minari part's peak includes the Parquet part's."),
    ]  # fmt: skip
    return "\n".join(lines) + "\n"


# Options that choose where the report goes, not what is measured: left out of the command shown.
_OUTPUT_OPTIONS = {"--json": 1, "--write-docs": 0, "--docs": 1, "--note": 1, "--work": 1}


def shown_command(argv: list[str]) -> str:
    kept, skip = [], 0
    for arg in argv:
        name = arg.split("=", 1)[0]
        if skip:
            skip -= 1
        elif name in _OUTPUT_OPTIONS:
            skip = _OUTPUT_OPTIONS[name] if "=" not in arg else 0
        else:
            kept.append(arg)
    return command_line("benchmarks.dataset", kept)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.dataset", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--labels", type=int, default=20_000, help="the large study's labels (default 20000)")
    parser.add_argument("--small", type=int, default=2_000, help="the small study's labels (default 2000)")
    parser.add_argument("--repeats", type=int, default=1, help="exports per size and kind (default 1)")
    parser.add_argument("--tracemalloc", action="store_true", help="one more dataset export per size, under tracemalloc")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK['small']} and {QUICK['labels']} labels")
    parser.add_argument("--note", default="", help="what else ran on the machine, for the report")
    parser.add_argument("--json", type=Path, help="write every figure here")
    parser.add_argument("--write-docs", action="store_true", help=f"write the section '{HEADING}' of --docs")
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--work", type=Path, help="keep the databases and exports here (default: a temporary folder)")
    # A process of its own for one export (the benchmark starts these itself).
    parser.add_argument("--child", choices=EXPORTS, help=argparse.SUPPRESS)
    parser.add_argument("--database", help=argparse.SUPPRESS)
    parser.add_argument("--experiment", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    # MuJoCo's bindings warn through absl of a deprecated attribute of the env's model, once per env made.
    logging.getLogger("absl").setLevel(logging.ERROR)
    if args.child:
        return run_child(args)
    raw = list(sys.argv[1:] if argv is None else argv)
    if args.quick:
        args.labels, args.small = QUICK["labels"], QUICK["small"]
    if not 0 < args.small < args.labels:
        parser.error("--small must be above 0 and below --labels")
    os.environ.setdefault("MUJOCO_GL", "egl")
    machine = Machine.now()
    if args.note:
        machine.extra["Beside it"] = args.note
    with tempfile.TemporaryDirectory(prefix="rbrl-dataset-bench-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        recorded = _segment_rows()
        report = Report(studies=[])
        for n in (args.small, args.labels):
            folder = work / f"study-{n}"
            folder.mkdir()
            study = build_study(f"sqlite:///{folder}/study.db", n, recorded)
            report.studies.append(study)
            print(f"{fmt(n)} labels: {fmt(study.segments)} segments, {fmt(study.database_mib)} MiB, "
                  f"built in {study.build_s:.1f} s", flush=True)  # fmt: skip
            for _ in range(args.repeats):
                for kind in EXPORTS:
                    result = measure(study, kind, folder)
                    report.runs.setdefault((n, kind), []).append(result)
                    print(f"  {kind}: {result['wall_s']:.1f} s, added {result['growth_mib']:.1f} MiB "
                          f"(peak {result['peak_mib']:.0f} MiB), output {result['check']}", flush=True)  # fmt: skip
            if args.tracemalloc:
                result = measure(study, "dataset", folder, tracemalloc=True)
                report.traced[n] = result["traced_peak_mib"]
                print(f"  dataset under tracemalloc: peak {result['traced_peak_mib']:.1f} MiB", flush=True)
    machine.finish()
    text = markdown(report, machine, shown_command(raw), args.repeats)
    print()
    print(text)
    if args.json:
        args.json.write_text(json.dumps(report.as_json(), indent=2, default=str))
    if args.write_docs:
        update_section(args.docs, HEADING, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
