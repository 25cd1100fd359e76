"""A study as datasets: its labels in Hugging Face `datasets` form, its segments as a Minari dataset.

`write_dataset(session, experiment_id=..., out=DIR)` writes

    DIR/README.md          the dataset card: the experiment's settings, classes, env, versions
    DIR/feedback.parquet   one row per label (every label, as labels.csv has them) with its
                           segments' arrays; `datasets.load_dataset(DIR)` reads it
    DIR/minari/<id>/       each labelled segment an episode; with MINARI_DATASETS_PATH=DIR/minari,
                           `minari.load_dataset(<id>)` reads it

The label columns are labels.csv's (app.export.tables `_label_rows`) and the platform ids are
sessions.csv's (app.enrolment.service `export_values`): one definition of each.

No whole study is held in memory: labels are read `tables.CHUNK_ROWS` at a time with their
segments' arrays, and each batch becomes one Parquet row group (built in Arrow straight from
the numpy arrays) before the next is read; Minari's episodes are replayed and appended chunk by
chunk. What is kept for the whole study is the sorted ids of the labelled segments (8 bytes
each, to give each row its episode index) and the participants' platform ids.
`benchmarks/dataset.py` measures it (docs/datasets.md). Both libraries are the optional extra
`rbrl-studio[datasets]`; without them `MissingExtra` (HTTP 501) says so.

A segment stores the k observations its actions were taken in, not the one after the last
action, nor per-step rewards; Minari needs both, so they are replayed in the env from the
stored MuJoCo states (`rewards` then sum to the segment's true return).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
import os
import threading
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, aliased

from app.conditions import RatingCondition, parse_conditions, shown_conditions
from app.arrays import array_from_bytes
from app.enrolment import service as enrolment
from app.errors import ErrorCode, Invalid, ServiceError
from app.export import tables
from app.models import Clip, Experiment, Label, Participant, Query, Segment, utcnow
from app.vocabulary import condition_name

EXTRA = "datasets"
PARQUET = "feedback.parquet"
MINARI_DIR = "minari"
ARRAYS = ("observations", "actions", "qpos", "qvel")


class MissingExtra(ServiceError):
    """The optional libraries of the dataset export are not installed."""

    status_code = 501
    code = ErrorCode.extra_not_installed


def require_extra(names: Sequence[str], needed_by: str) -> list[ModuleType]:
    """The modules `names` of the `datasets` extra, or MissingExtra naming what to install.

    `needed_by` names who needs them, for the message ("the dataset export").
    """
    modules, missing = [], []
    for name in names:
        try:
            modules.append(importlib.import_module(name))
        except ImportError:
            missing.append(name)
    if missing:
        raise MissingExtra(f"{needed_by} needs {' and '.join(missing)}: pip install 'rbrl-studio[{EXTRA}]'")
    return modules


def require_libraries() -> tuple[ModuleType, ModuleType]:
    """`datasets` and `minari`, or MissingExtra naming what to install (h5py: Minari's storage)."""
    datasets, minari, _ = require_extra(("datasets", "minari", "h5py"), "the dataset export")
    return datasets, minari


def software_version() -> str:
    try:
        return importlib.metadata.version("rbrl-studio")
    except importlib.metadata.PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown"


def minari_id(experiment_id: int) -> str:
    return f"rbrl-experiment-{experiment_id}-v0"


@dataclass(frozen=True)
class Written:
    """What `write_dataset` wrote."""

    out: Path
    labels: int
    episodes: int
    minari_id: str


# --- rows -----------------------------------------------------------------------------------

# Arrow types of labels.csv's columns; a column added there must be typed here (a KeyError says so).
_INT = ("label_id", "n_classes", "run_id", "query_id", "rating", "repeat_of_query_id", "repeats_label_id")
_FLOAT = ("query_score", "preference", "response_ms", "true_return_a", "true_return_b")
_BOOL = ("cant_tell", "skipped", "practice", "attention_check", "attention_passed")
_TIME = ("undone_at", "shown_at", "client_shown_at", "answered_at", "declined_at")
_TEXT = (
    "client_id", "participant_code", "condition", "feedback_kind", "query_kind", "rating_label", "external_id",
)  # fmt: skip
# labels.csv's `a;b` id columns become one column per side.
_SPLIT = {"clip_ids": ("clip_id_a", "clip_id_b"), "segment_ids": ("segment_id_a", "segment_id_b")}


def _columns(enrolled: list[str]) -> list[str]:
    columns: list[str] = []
    for c in tables.LABEL_COLUMNS:
        columns += _SPLIT.get(c, (c,))
    columns += enrolled
    columns += ["episode_a", "episode_b"]
    for side in ("a", "b"):
        columns += [f"{name}_{side}" for name in ARRAYS]
    return columns


def _features(datasets: ModuleType, columns: list[str]) -> Any:
    Value, Sequence_ = datasets.Value, datasets.Sequence

    def feature(column: str) -> Any:
        name = column.removesuffix("_a").removesuffix("_b")
        if name in ARRAYS:  # (steps, dim): float32 as the trainer stores them, float64 MuJoCo states
            return Sequence_(Sequence_(Value("float32" if name in ("observations", "actions") else "float64")))
        if column in _INT or name in ("clip_id", "segment_id", "episode"):
            return Value("int64")
        if column in _FLOAT:
            return Value("float64")
        if column in _BOOL:
            return Value("bool")
        if column in _TIME:
            return Value("timestamp[us, tz=UTC]")
        if column in _TEXT or column.startswith("url_"):
            return Value("string")
        raise KeyError(f"no dataset type for the column {column!r}")

    return datasets.Features({c: feature(c) for c in columns})


def _segment_ids(joined: str) -> tuple[int | None, int | None]:
    ids = [int(i) for i in joined.split(";")] if joined else []
    return (ids + [None, None])[0], (ids + [None, None])[1]


def _arrays(session: Session, ids: set[int]) -> dict[int, dict[str, np.ndarray]]:
    if not ids:
        return {}
    rows = session.execute(
        select(Segment.id, Segment.observations, Segment.actions, Segment.qpos, Segment.qvel).where(Segment.id.in_(ids))
    )
    return {i: {name: array_from_bytes(data) for name, data in zip(ARRAYS, blobs)} for i, *blobs in rows}


def _people(session: Session, experiment_id: int, enrolled: list[str]) -> dict[str, list[Any]]:
    """Each participant's platform ids, by code, as sessions.csv has them."""
    rows = session.execute(
        select(Participant.code, Participant.external_id, Participant.url_params, Participant.declined_at).where(
            Participant.experiment_id == experiment_id
        )
    )
    return {
        code: enrolment.export_values(enrolled, external_id=external_id, url_params=url_params, declined_at=declined_at)
        for code, external_id, url_params, declined_at in rows
    }


def _record_batches(
    session: Session, ctx: tables._Context, runs: set[int], enrolled: list[str], episodes: np.ndarray
) -> Iterator[list[dict[str, Any]]]:
    """One dict per label, in label order, a batch of labels (and their segments) at a time."""
    people = _people(session, ctx.experiment.id, enrolled)
    for batch in tables._label_rows(session, ctx):
        rows = [dict(zip(tables.LABEL_COLUMNS, row)) for row in batch]
        rows = [r for r in rows if r["run_id"] in runs]
        arrays = _arrays(session, {i for r in rows for i in _segment_ids(r["segment_ids"]) if i is not None})
        records = []
        for row in rows:
            record: dict[str, Any] = {}
            for column, value in row.items():
                if column in _SPLIT:
                    record.update(zip(_SPLIT[column], _segment_ids(value)))
                else:
                    record[column] = value
            record.update(zip(enrolled, people[row["participant_code"]]))
            for side in ("a", "b"):
                segment_id = record[f"segment_id_{side}"]
                record[f"episode_{side}"] = _episode_index(episodes, segment_id) if segment_id is not None else None
                for name in ARRAYS:
                    record[f"{name}_{side}"] = arrays[segment_id][name] if segment_id is not None else None
            records.append(record)
        yield records


def _labelled_segments(session: Session, runs: set[int]) -> np.ndarray:
    """The ids of the exported labels' segments, sorted (int64): Minari's episodes 0, 1, ..."""
    clip_a, clip_b = aliased(Clip), aliased(Clip)
    rows = session.execute(
        select(clip_a.segment_id, clip_b.segment_id)
        .select_from(Label)
        .join(Query, Query.id == Label.query_id)
        .join(clip_a, clip_a.id == Query.clip_a_id)
        .outerjoin(clip_b, clip_b.id == Query.clip_b_id)
        .where(Label.run_id.in_(runs))
        .distinct()
    )
    return np.unique(np.fromiter((i for pair in rows for i in pair if i is not None), dtype=np.int64))


def _episode_index(episodes: np.ndarray, segment_id: int) -> int:
    return int(np.searchsorted(episodes, segment_id))


# --- Parquet ----------------------------------------------------------------------------


def _nested(pa: ModuleType, arrays: list[np.ndarray | None], type_: Any) -> Any:
    """(steps, dim) arrays, None where a row has no segment on that side, as one Arrow array of
    `type_` (list of steps, each a list of numbers), built from the arrays' memory at once."""
    step_type = type_.value_type
    dtype = np.float32 if step_type.value_type == pa.float32() else np.float64
    present = [np.asarray(a, dtype) for a in arrays if a is not None]
    steps = np.zeros(len(arrays) + 1, np.int32)  # each row's first step
    np.cumsum([0 if a is None else len(a) for a in arrays], out=steps[1:])
    numbers = np.zeros(int(steps[-1]) + 1, np.int32)  # each step's first number
    if present:
        np.cumsum(np.repeat([a.shape[1] for a in present], [len(a) for a in present]), out=numbers[1:])
    flat = np.concatenate([a.reshape(-1) for a in present]) if present else np.zeros(0, dtype)
    rows = pa.ListArray.from_arrays(pa.array(numbers), pa.array(flat), type=step_type)
    return pa.ListArray.from_arrays(
        pa.array(steps), rows, type=type_, mask=pa.array([a is None for a in arrays], pa.bool_())
    )


def _table(pa: ModuleType, schema: Any, records: list[dict[str, Any]]) -> Any:
    """One batch of records as an Arrow table of the dataset's schema."""
    columns = []
    for field in schema:
        values = [r[field.name] for r in records]
        if field.name.removesuffix("_a").removesuffix("_b") in ARRAYS:
            columns.append(_nested(pa, values, field.type))
        else:
            columns.append(pa.array(values, type=field.type))
    return pa.Table.from_arrays(columns, schema=schema)


def _write_parquet(
    datasets: ModuleType, path: Path, features: Any, batches: Iterator[list[dict[str, Any]]]
) -> int:
    """Each batch of records as one row group of `path`, written as it comes; the rows written.

    The file is what `Dataset.to_parquet` writes (the features' schema with their `huggingface`
    metadata, and the same writer options), without the dataset's Arrow cache in between.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = features.arrow_schema
    # A `datasets` with DEFAULT_CDC_OPTIONS writes Parquet with content-defined chunking (so
    # that the Hub deduplicates its pages) and a page index, and says so in the file's metadata.
    cdc = getattr(datasets.config, "DEFAULT_CDC_OPTIONS", None)
    options = {"use_content_defined_chunking": cdc, "write_page_index": True} if cdc else {}
    written = 0
    with pq.ParquetWriter(path, schema, **options) as writer:
        for records in batches:
            if records:
                writer.write_table(_table(pa, schema, records))
                written += len(records)
        if cdc:
            writer.add_key_value_metadata({"content_defined_chunking": json.dumps(cdc)})
    return written


# --- Minari ---------------------------------------------------------------------------------

# Minari finds its root folder through an environment variable: one export sets it at a time.
_MINARI_ROOT_LOCK = threading.Lock()


def _replay(env: Any, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Step the env from each stored state with the stored action: the observation after the
    last action, each step's reward and ends, and the state after the last action."""
    import mujoco

    from app.environments import mujoco_model_data

    model, data = mujoco_model_data(env)
    env.reset(seed=0)
    rewards, terminations = [], []
    obs: Any = None
    for qpos, qvel, action in zip(arrays["qpos"], arrays["qvel"], arrays["actions"]):
        data.qpos[:], data.qvel[:] = qpos, qvel
        mujoco.mj_forward(model, data)
        obs, reward, terminated, _, _ = env.step(action)
        rewards.append(float(reward))
        terminations.append(bool(terminated))
    return {"obs": obs, "rewards": rewards, "terminations": terminations, "qpos": data.qpos.copy(), "qvel": data.qvel.copy()}


def _episode(minari: ModuleType, env: Any, arrays: dict[str, np.ndarray]) -> Any:
    after = _replay(env, arrays)
    k = len(after["rewards"])
    # The segment was cut from a longer episode: it ends truncated unless the env ended it.
    truncations = [False] * (k - 1) + [not after["terminations"][-1]]
    return minari.data_collector.EpisodeBuffer(
        observations=np.concatenate([arrays["observations"], np.asarray(after["obs"], np.float32)[None]]),
        actions=arrays["actions"],
        rewards=after["rewards"],
        terminations=after["terminations"],
        truncations=truncations,
        infos={
            "qpos": np.concatenate([arrays["qpos"], after["qpos"][None]]),
            "qvel": np.concatenate([arrays["qvel"], after["qvel"][None]]),
        },
    )


def _write_minari(
    session: Session, minari: ModuleType, experiment: Experiment, segment_ids: np.ndarray, root: Path, description: str
) -> None:
    import gymnasium
    import mujoco

    from app.environments import make_env

    env = make_env(experiment.env_id, experiment.env_kwargs)
    meaningful = experiment.ground_truth_meaningful
    dataset: Any = None
    try:
        for start in range(0, max(len(segment_ids), 1), tables.CHUNK_ROWS):
            chunk = segment_ids[start : start + tables.CHUNK_ROWS].tolist()
            arrays = _arrays(session, set(chunk))
            buffers = [_episode(minari, env, arrays[i]) for i in chunk]
            if dataset is None:
                dataset = _create_minari(minari, env, buffers, root, experiment, description, gymnasium, mujoco)
            else:
                dataset.update_dataset_from_buffer(buffers)
            metadata = {
                s.id: {"segment_id": s.id, "run_id": s.run_id, "env_step": s.env_step,
                       **({"true_return": s.true_return} if meaningful and s.true_return is not None else {})}
                for s in session.execute(
                    select(Segment.id, Segment.run_id, Segment.env_step, Segment.true_return).where(Segment.id.in_(chunk))
                )
            }  # fmt: skip
            dataset.storage.update_episode_metadata([metadata[i] for i in chunk], range(start, start + len(chunk)))
    finally:
        env.close()


def _create_minari(
    minari: ModuleType, env: Any, buffers: list[Any], root: Path, experiment: Experiment, description: str,
    gymnasium: ModuleType, mujoco: ModuleType,
) -> Any:  # fmt: skip
    with _MINARI_ROOT_LOCK, warnings.catch_warnings():
        # Minari warns of each piece of metadata left out (author, code link, eval env): none applies.
        warnings.simplefilter("ignore", UserWarning)
        before = os.environ.get("MINARI_DATASETS_PATH")
        os.environ["MINARI_DATASETS_PATH"] = str(root.resolve())  # Minari joins a relative one twice
        try:
            return minari.create_dataset_from_buffers(
                dataset_id=minari_id(experiment.id), buffer=buffers, env=env,
                algorithm_name="PPO on a reward model learnt from people's feedback (RbRL studio)",
                description=description,
                requirements=[f"gymnasium=={gymnasium.__version__}", f"mujoco=={mujoco.__version__}"],
                data_format="hdf5",  # Minari's default; its arrow format refuses float32 rows of a float64 space
            )  # fmt: skip
        finally:
            if before is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = before


# --- the dataset card ---------------------------------------------------------------------

_SETTINGS = (
    "env_kwargs", "segment_seconds", "segment_steps", "total_steps", "queue_size", "retrain_every", "query_selection",
    "flow", "condition_minutes", "break_minutes", "practice_queries", "questionnaire_after_condition",
    "questionnaire_final", "ground_truth_meaningful", "repeat_share", "repeats_train", "attention_share",
    "attention_min_pass_rate", "trainer_config", "source_dataset",
)  # fmt: skip


def _card(experiment: Experiment, conditions: list[str], written: Written, now: datetime) -> str:
    import gymnasium

    settings = {name: getattr(experiment, name) for name in _SETTINGS}
    classes = [
        f"- `{c.name}`"
        + (": " + ", ".join(f"{i} = {label}" for i, label in enumerate(c.class_labels)) if isinstance(c, RatingCondition)
           else ": `preference` 0.0 = the first clip (a), 1.0 = the second (b), 0.5 = equal")
        for c in parse_conditions(experiment.conditions)
        if c.name in conditions
    ]  # fmt: skip
    return f"""---
configs:
- config_name: default
  data_files: {PARQUET}
tags:
- reinforcement-learning
- human-feedback
---

# {experiment.name}: people's feedback on agent behaviour

Experiment {experiment.id} of an RbRL studio study, exported {tables.format_value(now)}:
{written.labels} labels of the conditions {", ".join(f"`{c}`" for c in conditions)}, on {written.episodes} segments.

- Environment: `{experiment.env_id}`, gymnasium {gymnasium.__version__}
- Software: rbrl-studio {software_version()}
- Minari dataset: `{written.minari_id}` in `{MINARI_DIR}/`

## Classes

{chr(10).join(classes)}

`rating` is the class index (0 the worst) and `rating_label` its name. A skip has `skipped` true and no
answer; "can't tell" has `cant_tell` true and no answer. Every label is here, as in labels.csv: those taken
back (`undone_at` set), practice ones (`practice`), answers to attention checks (`attention_check`, passed
or not in `attention_passed`) and repeats (`repeat_of_query_id`, `repeats_label_id`) included. The labels
given for real are those with `undone_at` null and `practice`, `skipped` and `attention_check` false.
`true_return_a`/`_b` are blank where the experiment says the env's reward is not its task.

## Columns

Each row has the columns of labels.csv (ids split per side: `clip_id_a`, `segment_id_a`, ...), the
participant's platform ids as sessions.csv has them (`external_id`, `declined_at`, `url_<name>`), and per
side (`_a`, the one clip of a rating; `_b`, the second clip of a preference): `observations`, `actions`
(steps × dim, float32), `qpos`, `qvel` (the MuJoCo state each action was taken in, float64) and `episode`,
the index of that segment in the Minari dataset.

## Loading

From this folder (`datasets.load_dataset(".")` reads the same rows, by the front matter above):

```python
import datasets
feedback = datasets.load_dataset("parquet", data_files="{PARQUET}", split="train").with_format("numpy")

import os
os.environ["MINARI_DATASETS_PATH"] = os.path.abspath("{MINARI_DIR}")  # this folder's, not ~/.minari/datasets
import minari
segments = minari.load_dataset("{written.minari_id}")
env = segments.recover_environment()
```

In the Minari dataset each episode is one segment: its stored observations and actions, the observation
after the last action and each step's reward replayed in the env from the stored MuJoCo states, and
those states in `infos["qpos"]`, `infos["qvel"]`. Episode metadata names its `segment_id`, `run_id` and
`env_step`.

## Experiment settings

```json
{json.dumps(settings, indent=2, ensure_ascii=False, default=str)}
```

## Conditions

```json
{json.dumps(shown_conditions(experiment.conditions), indent=2, ensure_ascii=False)}
```

## Instructions shown to participants

{experiment.instructions or "(none)"}
"""


# --- the export ---------------------------------------------------------------------------


def _chosen_runs(ctx: tables._Context, conditions: Sequence[str] | None) -> tuple[list[str], set[int]]:
    names = {run_id: condition_name(r.feedback_kind, r.n_classes) for run_id, r in ctx.runs.items()}
    known = [c.name for c in parse_conditions(ctx.experiment.conditions)]
    chosen = list(conditions) if conditions else known
    unknown = [c for c in chosen if c not in known]
    if unknown:
        raise Invalid(f"experiment {ctx.experiment.id} has no condition {', '.join(unknown)}; it has {', '.join(known)}")
    return chosen, {run_id for run_id, name in names.items() if name in chosen}


def write_dataset(
    session: Session, *, experiment_id: int, out: Path, conditions: Sequence[str] | None = None,
    now: datetime | None = None,
) -> Written:  # fmt: skip
    """Write the experiment's labels (of `conditions`, default all) and segments under `out`."""
    datasets, minari = require_libraries()
    now = now or utcnow()
    ctx = tables._context(session, experiment_id, now)
    chosen, runs = _chosen_runs(ctx, conditions)
    out.mkdir(parents=True, exist_ok=True)
    segment_ids = _labelled_segments(session, runs)
    enrolled = enrolment.export_columns(session, experiment_id=experiment_id)
    features = _features(datasets, _columns(enrolled))
    labels = _write_parquet(
        datasets, out / PARQUET, features, _record_batches(session, ctx, runs, enrolled, segment_ids)
    )
    written = Written(out=out, labels=labels, episodes=len(segment_ids), minari_id=minari_id(experiment_id))
    description = f"Segments of experiment {experiment_id} ({ctx.experiment.name}) that people labelled; see README.md."
    _write_minari(session, minari, ctx.experiment, segment_ids, out / MINARI_DIR, description)
    (out / "README.md").write_text(_card(ctx.experiment, chosen, written, now), encoding="utf-8")
    return written
