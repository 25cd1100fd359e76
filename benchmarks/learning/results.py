"""The learning benchmark's CSV files: their columns, writing them, reading runs back, taking runs in."""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.learning.grid import condition_label


RUN_FIELDS = (
    "env", "condition", "seed", "env_steps", "true_return", "episodes", "true_return_last100",
    "labels_used", "queries_asked", "reward_accuracy", "reward_spearman", "wall_s",
)
ROUND_FIELDS = (
    "env", "condition", "seed", "env_steps", "labels_total", "reward_loss", "reward_accuracy",
    "reward_spearman", "class_counts", "train_s",
)


def write_rows(path: Path, rows: Iterable[dict[str, Any]], fields: Sequence[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fields), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(row[k]) for k in fields})
    tmp.replace(path)


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def run_key(row: dict[str, Any]) -> tuple[str, str, int]:
    return (row["env"], row["condition"], int(row["seed"]))


def by_run(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str, int], list[dict[str, Any]]]:
    """Rows grouped by run (env, condition, seed), in their order."""
    grouped: dict[tuple[str, str, int], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        grouped[run_key(row)].append(row)
    return grouped


def read_csv_rows(path: Path) -> list[dict[str, str]]:
    """A CSV's rows as strings (written back unchanged by --merge and --take)."""
    with path.open(newline="") as f:
        return [dict(row) for row in csv.DictReader(f)]


@dataclass(frozen=True)
class Taken:
    """The rows of --out's CSVs after `take_runs`, and those of the runs they replace."""

    runs: list[dict[str, str]]
    rounds: list[dict[str, str]]
    retired_runs: list[dict[str, str]]
    retired_rounds: list[dict[str, str]]
    replaced: list[tuple[str, str, int]]
    added: list[tuple[str, str, int]]
    unchanged: list[tuple[str, str, int]]
    """Runs whose rows are already there as they are (a folder taken again as it grows)."""


def take_runs(
    runs: Sequence[dict[str, str]], rounds: Sequence[dict[str, str]],
    new_runs: Sequence[dict[str, str]], new_rounds: Sequence[dict[str, str]],
) -> Taken:
    """Every run of the new rows goes in; a run already there with its env, condition and seed
    is replaced, and its rows are returned apart so they can be kept (rows are CSV strings,
    written back unchanged). A run whose rows are already there, the same rows, stays as it is."""
    old_runs, fresh = by_run(runs), by_run(new_runs)
    unchanged = {key for key, rows in fresh.items() if old_runs.get(key) == rows}
    new_keys = set(fresh) - unchanged
    old_keys = set(old_runs)
    return Taken(
        runs=[row for row in runs if run_key(row) not in new_keys] + [r for r in new_runs if run_key(r) in new_keys],
        rounds=[row for row in rounds if run_key(row) not in new_keys] + [r for r in new_rounds if run_key(r) in new_keys],
        retired_runs=[row for row in runs if run_key(row) in new_keys],
        retired_rounds=[row for row in rounds if run_key(row) in new_keys],
        replaced=sorted(new_keys & old_keys),
        added=sorted(new_keys - old_keys),
        unchanged=sorted(unchanged),
    )


def take_from(source: Path, out: Path, retire: Path | None) -> Taken:
    """`--take`: the runs of another --out folder's CSVs into --out's, replacing those with the
    same env, condition and seed; the replaced runs' rows are appended to `<retire>-runs.csv` and
    `<retire>-rounds.csv`. Replacing without `retire` is refused and writes nothing."""
    def rows(path: Path) -> list[dict[str, str]]:
        return read_csv_rows(path) if path.exists() else []

    taken = take_runs(rows(out / "learning-runs.csv"), rows(out / "learning-rounds.csv"),
                      rows(source / "learning-runs.csv"), rows(source / "learning-rounds.csv"))
    if not taken.replaced and not taken.added and not taken.unchanged:
        raise SystemExit(f"--take: {source / 'learning-runs.csv'} holds no runs")
    if taken.replaced and retire is None:
        names = ", ".join(f"{condition_label(c)} seed {s} ({e})" for e, c, s in taken.replaced)
        raise SystemExit(f"--take would replace runs already in {out}: {names}; give --retire PREFIX "
                         "to keep their rows in PREFIX-runs.csv and PREFIX-rounds.csv")
    if taken.replaced:
        assert retire is not None
        for suffix, fields, retired in (("runs", RUN_FIELDS, taken.retired_runs),
                                        ("rounds", ROUND_FIELDS, taken.retired_rounds)):
            path = retire.with_name(f"{retire.name}-{suffix}.csv")
            write_rows(path, [*rows(path), *retired], fields)
    write_rows(out / "learning-runs.csv", taken.runs, RUN_FIELDS)
    write_rows(out / "learning-rounds.csv", taken.rounds, ROUND_FIELDS)
    return taken


def read_runs(path: Path) -> list[dict[str, Any]]:
    """learning-runs.csv back into runs: {env, condition, seed, rows, wall_s}."""
    parsed: list[dict[str, Any]] = []
    for raw in read_csv_rows(path):
        row: dict[str, Any] = raw  # a fresh dict per row: parsed in place
        row["seed"] = int(row["seed"])
        for k in ("env_steps", "episodes", "labels_used", "queries_asked"):
            row[k] = int(row[k])
        for k in ("true_return", "true_return_last100", "reward_accuracy", "reward_spearman", "wall_s"):
            row[k] = float(row[k]) if row[k] != "" else math.nan
        parsed.append(row)
    return [
        {"env": e, "condition": c, "seed": s, "rows": rows, "wall_s": rows[-1]["wall_s"], "rounds": []}
        for (e, c, s), rows in by_run(parsed).items()
    ]
