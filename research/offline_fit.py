"""Fit the reward model offline from an exported feedback dataset, and judge it on held-out labels.

    python -m research.offline_fit DATASET [--condition rating-4] [--held-out 0.2] [--seed 0] [--json]

DATASET is a folder that `python -m app export dataset ID --out DIR` wrote (docs/datasets.md).
Per condition, the labels given for real are split at random (seeded) into a training set and a
held-out set. The reward ensemble is trained on the first as the trainer trains it (one round of
`RewardEnsemble.train_ratings`, the paper's rating loss with the condition's n classes, or
`train_preferences`, Bradley–Terry) and judged on the second:

- Spearman of the ensemble-mean predicted return with the true return, over the held-out labels'
  segments (`trainer.rl.evaluation`, the rule of the trainer's own held-out check), where the
  dataset has true returns;
- ratings: each held-out segment's predicted class, the most likely class of Q with the
  boundaries R̄_i placed from the training labels (`trainer.rl.selection.class_probabilities`,
  the trainer's rule for the class of a segment nobody rated), against the class given, per class
  and overall;
- preferences: the share of held-out pairs whose preferred side the model gives P(a≻b) > 0.5 or
  < 0.5 as the answer says (`RewardEnsemble.preference_accuracy`); "equally good" answers are
  left out of it and counted.

So a study's labels can be judged without another training run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.export.feedback_dataset import PARQUET, MissingExtra, require_extra
from app.vocabulary import PREFERENCE, RATING
from run_settings.sections import RewardModelConfig
from trainer.rl.evaluation import return_spearman
from trainer.rl.reward_model import RewardEnsemble
from trainer.rl.selection import class_probabilities

DEFAULT_HELD_OUT = 0.2

# feedback.parquet's columns this reads (docs/datasets.md, "What is in it").
_SCALARS = (
    "label_id", "condition", "feedback_kind", "n_classes", "rating", "rating_label", "preference", "undone_at",
    "practice", "skipped", "cant_tell", "attention_check", "segment_id_a", "segment_id_b", "true_return_a",
    "true_return_b",
)  # fmt: skip
_ARRAYS = ("observations_a", "actions_a", "observations_b", "actions_b")


class FitError(Exception):
    """The dataset or the options cannot be fitted: the message says why (exit status 2)."""


@dataclass(frozen=True)
class ClassResult:
    """One rating class among the held-out labels."""

    rating: int
    name: str | None  # the class's label as the dataset names it (`rating_label`)
    given: int  # held-out labels given this class
    predicted: int  # held-out labels the model puts in this class
    correct: int  # given and predicted this class
    accuracy: float | None  # correct / given; None for a class no held-out label has


@dataclass(frozen=True)
class ConditionFit:
    """The fit of one condition: what it was trained on and how it did on the held-out labels."""

    condition: str
    kind: str
    n_classes: int | None
    rows: int  # the dataset's rows of this condition
    left_out: dict[str, int]  # rows that are no label given for real, by reason (LEFT_OUT)
    labels: int  # labels given for real: train + held out
    train: int
    held_out: int
    label_ids: list[int]  # the labels given for real
    held_out_label_ids: list[int]
    train_accuracy: float | None  # the trainer's own figure, on the training labels
    epochs: int
    spearman: float | None  # None: fewer than two held-out segments with a true return
    spearman_segments: int  # held-out segments with a true return, each counted once
    accuracy: float | None  # correct / judged; None when nothing is judged
    correct: int
    judged: int  # ratings: every held-out label; preferences: those not "equally good"
    equal_left_out: int  # preferences: held-out "equally good" answers, not judged
    classes: list[ClassResult]  # ratings only


@dataclass(frozen=True)
class FitReport:
    dataset: str
    rows: int  # all rows of feedback.parquet
    held_out_share: float
    seed: int
    reward: dict[str, Any]  # the RewardModelConfig trained with
    conditions: list[ConditionFit]


# --- reading the dataset -----------------------------------------------------------------------


@dataclass(frozen=True)
class _Rows:
    scalars: list[dict[str, Any]]  # one dict per row, the _SCALARS columns
    table: Any  # the pyarrow table, for the arrays of the rows taken


def _read(dataset_dir: Path) -> _Rows:
    path = dataset_dir / PARQUET
    if not path.is_file():
        raise FitError(f"{dataset_dir} has no {PARQUET}: give a folder that `python -m app export dataset` wrote")
    (parquet,) = require_extra(("pyarrow.parquet",), "the offline fit")
    try:
        schema = parquet.read_schema(path)
        missing = [c for c in (*_SCALARS, *_ARRAYS) if c not in schema.names]
        if missing:
            raise FitError(f"{path} is not an exported feedback dataset: it has no column {', '.join(missing)}")
        table = parquet.read_table(path, columns=[*_SCALARS, *_ARRAYS])
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid (not Parquet) is a ValueError
        raise FitError(f"cannot read {path}: {exc}") from None
    return _Rows(table.select(list(_SCALARS)).to_pylist(), table)


# Why a row is no label given for real, in the order they are looked for and reported.
LEFT_OUT = ("undone", "practice", "attention check", "skipped", "can't tell", "no answer")


def _left_out_reason(row: dict[str, Any]) -> str | None:
    """Why a row is no label given for real (docs/datasets.md), or None: it is one."""
    if row["undone_at"] is not None:
        return "undone"
    if row["practice"]:
        return "practice"
    if row["attention_check"]:
        return "attention check"
    if row["skipped"]:
        return "skipped"
    if row["cant_tell"]:
        return "can't tell"
    if row["rating" if row["feedback_kind"] == RATING else "preference"] is None:
        return "no answer"
    return None


def _stack(table: Any, column: str, rows: list[int], condition: str) -> np.ndarray:
    """(B, k, dim) float32 segments of `rows`; all of a condition's segments have one shape."""
    try:
        segments = [np.asarray(v, dtype=np.float32) for v in table.column(column).take(rows).to_pylist()]
    except (TypeError, ValueError):  # a ragged or missing segment
        raise FitError(f"{condition}: a label has no (steps × dim) segment in {column}") from None
    shapes = {s.shape for s in segments}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise FitError(f"{condition}: the segments of {column} differ in shape ({', '.join(map(str, sorted(shapes)))})")
    return np.stack(segments)


# --- the fit -----------------------------------------------------------------------------------


def fit(
    dataset_dir: Path, *, condition: str | None = None, held_out: float = DEFAULT_HELD_OUT, seed: int = 0,
    reward: RewardModelConfig = RewardModelConfig(),
) -> FitReport:  # fmt: skip
    """Fit each condition of the dataset (or only `condition`) on a seeded random (1 − held_out)
    of its labels given for real, and judge it on the rest."""
    if not 0.0 < held_out < 1.0:
        raise FitError(f"the share held out must lie between 0 and 1, not {held_out}")
    rows = _read(dataset_dir)
    names = list(dict.fromkeys(r["condition"] for r in rows.scalars))  # in the order labels came
    if not names:
        raise FitError(f"{dataset_dir / PARQUET} has no labels")
    if condition is not None and condition not in names:
        raise FitError(f"{dataset_dir} has no condition {condition}; it has {', '.join(names)}")
    chosen = [condition] if condition is not None else names
    fits = [_fit_condition(rows, name, held_out=held_out, seed=seed, reward=reward) for name in chosen]
    return FitReport(
        dataset=str(dataset_dir), rows=len(rows.scalars), held_out_share=held_out, seed=seed,
        reward=dataclasses.asdict(reward), conditions=fits,
    )  # fmt: skip


@dataclass(frozen=True)
class _Labels:
    """One condition's labels given for real, in the dataset's order, split in two."""

    rows: list[dict[str, Any]]  # their _SCALARS columns
    arrays: dict[str, np.ndarray]  # each of _ARRAYS (those of side b for preferences only): (B, k, dim)
    train: np.ndarray  # positions in `rows`, ascending
    held: np.ndarray

    def values(self, column: str, part: np.ndarray) -> list[Any]:
        return [self.rows[i][column] for i in part]


def _fit_condition(rows: _Rows, name: str, *, held_out: float, seed: int, reward: RewardModelConfig) -> ConditionFit:
    indices = [i for i, r in enumerate(rows.scalars) if r["condition"] == name]
    first = rows.scalars[indices[0]]
    kind, n_classes = first["feedback_kind"], first["n_classes"]
    if kind not in (RATING, PREFERENCE):
        raise FitError(f"{name}: unknown feedback kind {kind!r}")
    reasons = Counter(_left_out_reason(rows.scalars[i]) for i in indices)
    used = [i for i in indices if _left_out_reason(rows.scalars[i]) is None]
    n_held = round(len(used) * held_out)
    if n_held < 1 or n_held >= len(used):
        raise FitError(
            f"{name} has {len(used)} label{'s' if len(used) != 1 else ''} given for real: too few to hold "
            f"{held_out:.0%} out and train on the rest"
        )
    columns = _ARRAYS if kind == PREFERENCE else _ARRAYS[:2]
    arrays = {column: _stack(rows.table, column, used, name) for column in columns}
    if kind == PREFERENCE and arrays["observations_a"].shape[1:] != arrays["observations_b"].shape[1:]:
        raise FitError(f"{name}: the first and second segments of the pairs differ in shape")
    # Each condition its own generator from the seed: its split and model do not depend on which
    # other conditions are fitted with it.
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(used))
    labels = _Labels(
        rows=[rows.scalars[i] for i in used], arrays=arrays, train=np.sort(order[n_held:]), held=np.sort(order[:n_held])
    )
    common: dict[str, Any] = {
        "condition": name, "kind": kind, "n_classes": n_classes, "rows": len(indices),
        "left_out": {reason: reasons[reason] for reason in LEFT_OUT if reasons[reason]},
        "labels": len(used), "train": len(labels.train), "held_out": n_held,
        "label_ids": [int(r["label_id"]) for r in labels.rows],
        "held_out_label_ids": [int(i) for i in labels.values("label_id", labels.held)],
    }  # fmt: skip
    if kind == RATING:
        return _fit_ratings(labels, n_classes, rng, seed, reward, common)
    return _fit_preferences(labels, rng, seed, reward, common)


def _held_out_spearman(ensemble: RewardEnsemble, labels: _Labels, sides: Sequence[str]) -> tuple[float | None, int]:
    """Spearman over the held-out labels' segments that have a true return, each segment once."""
    seen: dict[int, tuple[int, str]] = {}  # segment id -> the (position, side) it is read from
    for i in labels.held:
        for side in sides:
            row = labels.rows[i]
            if row[f"true_return_{side}"] is not None:
                seen.setdefault(int(row[f"segment_id_{side}"]), (int(i), side))
    if not seen:
        return None, 0
    picked = list(seen.values())
    observations = np.stack([labels.arrays[f"observations_{side}"][i] for i, side in picked])
    actions = np.stack([labels.arrays[f"actions_{side}"][i] for i, side in picked])
    true_returns = np.array([labels.rows[i][f"true_return_{side}"] for i, side in picked], dtype=np.float64)
    value = return_spearman(ensemble, observations, actions, true_returns)
    return (value if math.isfinite(value) else None), len(picked)


def _fit_ratings(
    labels: _Labels, n_classes: int, rng: np.random.Generator, seed: int, reward: RewardModelConfig,
    common: dict[str, Any],
) -> ConditionFit:  # fmt: skip
    observations, actions = labels.arrays["observations_a"], labels.arrays["actions_a"]
    ratings = np.array(labels.values("rating", np.arange(len(labels.rows))), dtype=np.int64)
    train, held = labels.train, labels.held
    ensemble = RewardEnsemble(observations.shape[2], actions.shape[2], reward, seed=seed)
    report = ensemble.train_ratings(observations[train], actions[train], ratings[train], n_classes, rng)
    # The boundaries R̄_i come from the training labels only: the held-out classes are the answers.
    q = class_probabilities(
        ensemble.member_segment_returns(observations[held], actions[held]),
        ensemble.member_segment_returns(observations[train], actions[train]),
        ratings[train], n_classes, ensemble.config.k,
    )  # fmt: skip
    predicted, given = q.argmax(axis=1), ratings[held]
    # Class names as the dataset gives them (the run's class labels); the held-out rows may lack some.
    names = {r["rating"]: r["rating_label"] for r in labels.rows}
    classes = []
    for c in range(n_classes):
        n_given, n_correct = int((given == c).sum()), int(((given == c) & (predicted == c)).sum())
        classes.append(ClassResult(
            rating=c, name=names.get(c), given=n_given, predicted=int((predicted == c).sum()),
            correct=n_correct, accuracy=n_correct / n_given if n_given else None,
        ))  # fmt: skip
    correct = int((predicted == given).sum())
    spearman, segments = _held_out_spearman(ensemble, labels, ("a",))
    return ConditionFit(
        **common, train_accuracy=report.accuracy, epochs=report.epochs, spearman=spearman,
        spearman_segments=segments, accuracy=correct / len(held), correct=correct, judged=len(held),
        equal_left_out=0, classes=classes,
    )  # fmt: skip


def _fit_preferences(
    labels: _Labels, rng: np.random.Generator, seed: int, reward: RewardModelConfig, common: dict[str, Any]
) -> ConditionFit:
    segments = [labels.arrays[column] for column in _ARRAYS]  # obs a, act a, obs b, act b
    preferences = np.array(labels.values("preference", np.arange(len(labels.rows))), dtype=np.float64)
    train, held = labels.train, labels.held
    ensemble = RewardEnsemble(segments[0].shape[2], segments[1].shape[2], reward, seed=seed)
    report = ensemble.train_preferences(*(s[train] for s in segments), preferences[train], rng)
    judged = int((preferences[held] != 0.5).sum())
    accuracy: float | None = None
    correct = 0
    if judged:
        # The share of decided pairs ranked as answered: the one rule of the trainer's accuracy.
        accuracy = ensemble.preference_accuracy(*(s[held] for s in segments), preferences[held])
        correct = round(accuracy * judged)
    spearman, n_segments = _held_out_spearman(ensemble, labels, ("a", "b"))
    train_accuracy = report.accuracy if math.isfinite(report.accuracy) else None  # NaN: every pair equal
    return ConditionFit(
        **common, train_accuracy=train_accuracy, epochs=report.epochs, spearman=spearman,
        spearman_segments=n_segments, accuracy=accuracy, correct=correct, judged=judged,
        equal_left_out=len(held) - judged, classes=[],
    )  # fmt: skip


# --- the report as text --------------------------------------------------------------------------


def _aligned(rows: list[list[str]], left: int = 1) -> list[str]:
    """Columns padded to one width; the first `left` columns flush left, the others right."""
    widths = [max(len(r[j]) for r in rows) for j in range(len(rows[0]))]
    return [
        "  ".join(cell.ljust(w) if j < left else cell.rjust(w) for j, (cell, w) in enumerate(zip(r, widths))).rstrip()
        for r in rows
    ]


def _share(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _spearman_text(c: ConditionFit) -> str:
    if c.spearman_segments == 0:
        return "no true returns"
    if c.spearman is None:
        return f"- ({c.spearman_segments} segment{'s' if c.spearman_segments != 1 else ''})"
    return f"{c.spearman:.3f} ({c.spearman_segments} segments)"


def _accuracy_text(c: ConditionFit) -> str:
    text = "-" if c.accuracy is None else f"{c.accuracy:.2f} ({c.correct} of {c.judged})"
    return text + (f", {c.equal_left_out} equal left out" if c.equal_left_out else "")


def format_report(report: FitReport) -> str:
    share = f"{report.held_out_share:.0%} of each condition's labels held out"
    lines = [f"{report.dataset}: {report.rows} rows; {share} (seed {report.seed})", ""]
    table = [["condition", "labels", "train", "held out", "Spearman, held out", "accuracy, held out",
              "train accuracy", "epochs"]]  # fmt: skip
    for c in report.conditions:
        table.append([c.condition, str(c.labels), str(c.train), str(c.held_out), _spearman_text(c),
                      _accuracy_text(c), _share(c.train_accuracy), str(c.epochs)])  # fmt: skip
    lines += _aligned(table)
    for c in report.conditions:
        if c.left_out:
            reasons = ", ".join(f"{n} {reason}" for reason, n in c.left_out.items())
            n = sum(c.left_out.values())
            lines.append(f"{c.condition}: {n} row{'s' if n != 1 else ''} left out ({reasons})")
    for c in report.conditions:
        if c.classes:
            lines += ["", f"{c.condition}, held-out labels per class:"]
            classes = [["class", "given", "predicted", "correct", "accuracy"]]
            classes += [[f"{r.rating} {r.name or ''}".rstrip(), str(r.given), str(r.predicted), str(r.correct),
                         _share(r.accuracy)] for r in c.classes]  # fmt: skip
            lines += ["  " + line for line in _aligned(classes)]
    return "\n".join(lines)


# --- command line --------------------------------------------------------------------------------


def _share_arg(text: str) -> float:
    value = float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"a share between 0 and 1, not {text}")
    return value


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"at least 1, not {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m research.offline_fit",
        description="Fit the reward model on an exported feedback dataset and judge it on held-out labels.",
    )
    parser.add_argument("dataset", type=Path, help="a folder `python -m app export dataset` wrote")
    parser.add_argument("--condition", help="fit this condition only (default: each the dataset has)")
    parser.add_argument("--held-out", type=_share_arg, default=DEFAULT_HELD_OUT,
                        help=f"share of each condition's labels held out (default {DEFAULT_HELD_OUT})")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="of the split and the model (default 0)")
    epochs = RewardModelConfig.epochs
    parser.add_argument("--epochs", type=_positive, default=epochs,
                        help=f"most epochs of the one training round (the trainer's: {epochs})")  # fmt: skip
    parser.add_argument("--threads", type=_positive, help="torch threads (default: torch's)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    args = parser.parse_args(argv)
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    try:
        report = fit(
            args.dataset, condition=args.condition, held_out=args.held_out, seed=args.seed,
            reward=RewardModelConfig(epochs=args.epochs),
        )  # fmt: skip
    except (FitError, MissingExtra) as exc:
        print(f"error: {getattr(exc, 'message', exc)}", file=sys.stderr)
        return 2
    print(json.dumps(dataclasses.asdict(report), indent=2) if args.json else format_report(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
