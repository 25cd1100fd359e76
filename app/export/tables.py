"""CSV export: one file per table, or a zip of all, streamed in chunks.

Tables (`TABLES`): `labels` (every label, undone and practice ones included, with its
timing), `sessions` (one row per participant: condition order and, per condition, its run,
start, end, finish, labels given and labels per minute), `questionnaires` (one row per
answered item), `runs`, `metrics`, and `consistency` (one row per participant and condition:
re-shown clips and test–retest agreement, app.raters.repeats). In `labels`, a repeat
names the query it re-shows and the label it repeats, and an attention check's answer is marked
(`attention_check`, `attention_passed`); `sessions` has each participant's checks answered and
passed, pass rate and whether they failed (app.raters.attention). Every table with a row per participant
(`sessions`, `consistency`) ends with what self-enrolment stored: `external_id`, `declined_at`
and a `url_<name>` column per URL parameter of the enrolment link (app.enrolment.service);
before them `sessions` says how each study ended (enrolment.ENDING_COLUMNS: arrival, turned
away, finished, the code the last page showed, with its kind, as stored when it was shown, and
every platform session id they arrived with). `labels` names `external_id`.

In `sessions`, a condition's *labels* are the labels given for real (app.vocabulary.given:
neither practice, undone nor skipped) — the number the participant's own "Labels given"
counter shows; skips are counted in `skipped`. Its *labels per minute* are those labels over
its `active_minutes` (app.vocabulary.active_time, the dashboard's window: from `started_at` to
`finished_at`, or to `ends_at` if the time ran out first, less the pauses with no clip on
offer); both are blank while the condition has not started or is still running, since they would
still change. `ended_early` says why a timed condition was cut short (app.vocabulary.EarlyEnd:
`run_done`, `run_failed`, `run_stopped`, `turned_away`), blank when it ran its time.

CSV as Python's `csv` module writes it (RFC 4180: comma, double quotes, CRLF), UTF-8 without
a byte-order mark, one header row. Times are ISO-8601 in UTC with a `Z`, to the microsecond;
booleans are `true`/`false`; a missing value is an empty field. Rows are read `yield_per`
rows at a time and each batch is written and sent before the next is read, so an export
never holds a whole table in memory.
"""

from __future__ import annotations

import csv
import io
import json
import zipfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from itertools import groupby
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session, aliased

from app.enrolment import service as enrolment
from app.errors import NotFound
from app.models import (
    Assignment,
    AttentionCheck,
    Clip,
    Experiment,
    Label,
    Metric,
    Participant,
    Query,
    QuestionnaireResponse,
    Run,
    Segment,
)
from app.participants import flow
from app.raters import attention, repeats
from app.vocabulary import MetricName, active_time, answered, condition_name, count_given, count_skips, given

CHUNK_ROWS = 500
TABLES = ("labels", "sessions", "questionnaires", "runs", "metrics", "consistency")


def format_value(value: Any) -> str:
    """One CSV field: UTC ISO-8601 times, true/false, JSON for lists and dicts, '' for None."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, datetime):
        if value.tzinfo is None:
            raise ValueError("naive datetime in export")
        return value.astimezone(timezone.utc).isoformat(timespec="microseconds").replace("+00:00", "Z")
    if isinstance(value, (list, dict)):
        return json.dumps(value, ensure_ascii=False)
    return str(value)


# What a spreadsheet may take as the start of a formula (the full-width forms too), and the
# blanks it skips before looking.
_FORMULA_STARTS = ("=", "+", "-", "@", "\uff1d", "\uff0b", "\uff0d", "\uff20")
_BLANKS = " \t\r\n\x0b\x0c\u00a0\u3000"


def escape_text(value: Any) -> Any:
    """The one rule for every text cell of every table: text that a spreadsheet could run as a
    formula (its first non-blank character starts one, or it starts with a tab or line break)
    gets a leading '. Numbers, times and booleans are not text and stay as they are."""
    if not isinstance(value, str):
        return value
    if value.lstrip(_BLANKS).startswith(_FORMULA_STARTS) or value[:1] in ("\t", "\r", "\n"):
        return "'" + value
    return value


def _joined(*values: Any) -> str:
    """Several ids in one field, `a;b`; missing ones left out."""
    return ";".join(str(v) for v in values if v is not None)


@dataclass(frozen=True)
class _Context:
    experiment: Experiment
    runs: dict[int, Run]
    now: datetime  # when the export was made: decides which conditions are still running


def _context(session: Session, experiment_id: int, now: datetime | None = None) -> _Context:
    experiment = session.get(Experiment, experiment_id)
    if experiment is None:
        raise NotFound(f"unknown experiment {experiment_id}")
    runs = {r.id: r for r in session.scalars(select(Run).where(Run.experiment_id == experiment_id))}
    return _Context(experiment, runs, now if now is not None else datetime.now(timezone.utc))


def _stream(session: Session, statement: Any) -> Iterator[Sequence[Any]]:
    """The statement's rows in batches of CHUNK_ROWS, fetched as they are needed."""
    result = session.execute(statement.execution_options(yield_per=CHUNK_ROWS))
    yield from result.partitions()


# --- the tables --------------------------------------------------------------------------


LABEL_COLUMNS = [
    "label_id", "client_id", "participant_code", "external_id", "condition", "feedback_kind", "n_classes", "run_id",
    "query_id", "query_kind", "query_score", "clip_ids", "segment_ids", "rating", "rating_label",
    "preference", "cant_tell", "skipped", "practice", "undone_at", "shown_at", "client_shown_at",
    "answered_at", "response_ms", "true_return_a", "true_return_b", "repeat_of_query_id", "repeats_label_id",
    "attention_check", "attention_passed",
]  # fmt: skip


def _label_rows(session: Session, ctx: _Context) -> Iterator[list[list[Any]]]:
    clip_a, clip_b = aliased(Clip), aliased(Clip)
    seg_a, seg_b = aliased(Segment), aliased(Segment)
    # A repeat (app.raters.repeats) is marked with the label it repeats: the standing label
    # of the query it re-shows.
    original = aliased(Label)
    repeats_label = (
        select(func.max(original.id))
        .where(
            original.query_id == Query.repeat_of_query_id,
            original.participant_id == Label.participant_id,
            original.undone_at.is_(None),
        )
        .scalar_subquery()
    )
    statement = (
        select(
            Label.id, Label.client_id, Participant.code, Participant.external_id, Label.run_id, Label.query_id, Query.kind, Query.score,
            Query.clip_a_id, Query.clip_b_id, clip_a.segment_id, clip_b.segment_id, Label.rating,
            Label.preference, Label.cant_tell, Label.skipped, Label.practice, Label.undone_at, Label.shown_at,
            Label.client_shown_at, Label.answered_at, Label.response_ms, seg_a.true_return, seg_b.true_return,
            Query.repeat_of_query_id, repeats_label, Label.attention_check, AttentionCheck.expected_class,
            AttentionCheck.clip_id,
        )
        .join(Run, Run.id == Label.run_id)
        .join(Participant, Participant.id == Label.participant_id)
        .join(Query, Query.id == Label.query_id)
        .join(clip_a, clip_a.id == Query.clip_a_id)
        .join(seg_a, seg_a.id == clip_a.segment_id)
        .outerjoin(clip_b, clip_b.id == Query.clip_b_id)
        .outerjoin(seg_b, seg_b.id == clip_b.segment_id)
        .outerjoin(AttentionCheck, AttentionCheck.id == Query.attention_check_id)
        .where(Run.experiment_id == ctx.experiment.id)
        .order_by(Label.id)
    )  # fmt: skip
    meaningful = ctx.experiment.ground_truth_meaningful
    for batch in _stream(session, statement):
        rows = []
        for (label_id, client_id, code, external_id, run_id, query_id, kind, score, clip_a_id, clip_b_id, seg_a_id, seg_b_id,
             rating, preference, cant_tell, skipped, practice, undone_at, shown_at, client_shown_at, answered_at,
             response_ms, return_a, return_b, repeat_of, repeats_label_id, is_check, expected_class,
             preferred_clip_id) in batch:  # fmt: skip
            run = ctx.runs[run_id]
            labels = run.class_labels
            rating_label = labels[rating] if rating is not None and 0 <= rating < len(labels) else None
            rows.append([
                label_id, client_id, code, external_id, condition_name(run.feedback_kind, run.n_classes), run.feedback_kind, run.n_classes, run_id,
                query_id, kind, score, _joined(clip_a_id, clip_b_id), _joined(seg_a_id, seg_b_id), rating,
                rating_label, preference, cant_tell, skipped, practice, undone_at, shown_at, client_shown_at,
                answered_at, response_ms, return_a if meaningful else None, return_b if meaningful else None,
                repeat_of, repeats_label_id if repeat_of is not None else None, is_check,
                attention.passes(
                    kind=kind, expected_class=expected_class, preferred_clip_id=preferred_clip_id, clip_a_id=clip_a_id,
                    clip_b_id=clip_b_id, rating=rating, preference=preference, skipped=skipped, cant_tell=cant_tell,
                ) if is_check else None,
            ])  # fmt: skip
        yield rows


_ASSIGNMENT_FIELDS = (
    "run_id", "condition", "started_at", "ends_at", "finished_at", "labels", "skipped", "labels_per_minute",
    "pauses", "paused_minutes",  # the clock stood still with no clip on offer (app.participants.clock)
    "active_minutes",  # the time a clip was on offer, what labels_per_minute divides by; blank as it is
    "ended_early",  # why it was cut short (app.vocabulary.EarlyEnd); blank: it ran its time, or goes on
)  # fmt: skip


def _max_assignments(session: Session, ctx: _Context) -> int:
    per_participant = (
        select(func.count(Assignment.id).label("n"))
        .join(Participant, Participant.id == Assignment.participant_id)
        .where(Participant.experiment_id == ctx.experiment.id)
        .group_by(Assignment.participant_id)
        .subquery()
    )
    most = session.scalar(select(func.max(per_participant.c.n))) or 0
    return max(most, len(ctx.experiment.conditions))


# Attention checks (app.raters.attention), over all of the participant's conditions.
_ATTENTION_COLUMNS = ["attention_checks", "attention_passed", "attention_pass_rate", "attention_failed"]


def _session_columns(n: int) -> list[str]:
    columns = ["participant_code", "created_at", "stage_index", "stage_started_at", "condition_order"]
    for i in range(1, n + 1):
        columns += [f"condition_{i}_{name}" for name in _ASSIGNMENT_FIELDS]
    return columns + _ATTENTION_COLUMNS


def _session_rows(session: Session, ctx: _Context, n: int, enrolled: list[str]) -> Iterator[list[list[Any]]]:
    """One row per participant; their conditions, in order, in columns condition_1_*, condition_2_*...;
    then what self-enrolment stored (the `enrolled` columns of enrolment.export_columns)."""
    # Counts per (participant, run), joined in SQL so that the participants still stream.
    counts = (
        select(
            Label.participant_id, Label.run_id,
            count_given().label("labels"), count_skips().label("skipped"),
        )
        .join(Participant, Participant.id == Label.participant_id)
        .where(Participant.experiment_id == ctx.experiment.id, *answered())
        .group_by(Label.participant_id, Label.run_id)
        .subquery()
    )  # fmt: skip
    statement = (
        select(
            Participant.id, Participant.code, Participant.created_at, Participant.stage_index,
            Participant.stage_started_at, Assignment.run_id, Assignment.started_at, Assignment.ends_at,
            Assignment.finished_at, counts.c.labels, counts.c.skipped,
            Participant.external_id, Participant.url_params, Participant.declined_at,
            Assignment.pauses, Assignment.paused_s, Assignment.paused_since, Participant.turned_away_at,
            Participant.code_shown, Participant.code_kind, Participant.session_ids,
            Assignment.ended_early,
        )
        .outerjoin(Assignment, Assignment.participant_id == Participant.id)
        .outerjoin(
            counts, (counts.c.participant_id == Assignment.participant_id) & (counts.c.run_id == Assignment.run_id)
        )
        .where(Participant.experiment_id == ctx.experiment.id)
        .order_by(Participant.id, Assignment.position)
    )  # fmt: skip
    checks = {r.participant_id: r for r in attention.results(session, experiment=ctx.experiment)}
    link = enrolment.get_link(session, experiment_id=ctx.experiment.id)
    carry: list[Sequence[Any]] = []  # a participant's rows split across two batches

    def row(group: list[Sequence[Any]]) -> list[Any]:
        _, code, created_at, stage_index, stage_started_at = group[0][:5]
        assignments = [g for g in group if g[5] is not None]
        conditions = [condition_name(ctx.runs[g[5]].feedback_kind, ctx.runs[g[5]].n_classes) for g in assignments]
        out = [code, created_at, stage_index, stage_started_at, ";".join(conditions)]
        for i in range(n):
            if i < len(assignments):
                run_id, started_at, ends_at, finished_at, labels, skipped = assignments[i][5:11]
                pauses, paused_s, paused_since = assignments[i][14:17]
                labels, skipped = int(labels or 0), int(skipped or 0)
                active = active_time(
                    started_at=started_at, ends_at=ends_at, finished_at=finished_at, now=ctx.now,
                    paused_s=paused_s or 0.0, paused_since=paused_since,
                )  # fmt: skip
                rate = active.final_labels_per_minute(labels)
                out += [run_id, conditions[i], started_at, ends_at, finished_at, labels, skipped, rate,
                        int(pauses or 0), active.paused_minutes if started_at is not None else None,
                        active.minutes if active.over else None, assignments[i].ended_early]  # fmt: skip
            else:
                out += [None] * len(_ASSIGNMENT_FIELDS)
        check = checks.get(group[0][0])
        if check is not None:
            out += [check.answered, check.passed, check.pass_rate, check.failed]
        else:
            out += [0, 0, None, False]
        external_id, url_params, declined_at = group[0][11:14]
        turned_away_at, code_shown, code_kind, session_ids = group[0][17:21]
        last = flow.stages_for(ctx.experiment, len(assignments))[-1]
        left = declined_at is not None or turned_away_at is not None
        finished = last.kind == "thanks" and stage_index == last.index and not left
        out += enrolment.ending_values(
            link, external_id=external_id, created_at=created_at, declined_at=declined_at,
            turned_away_at=turned_away_at, finished_at=stage_started_at if finished else None,
            failed_checks=check is not None and check.failed, code_shown=code_shown, code_kind=code_kind,
            session_ids=session_ids,
        )  # fmt: skip
        return out + enrolment.export_values(
            enrolled, external_id=external_id, url_params=url_params, declined_at=declined_at
        )

    for batch in _stream(session, statement):
        groups = [list(g) for _, g in groupby([*carry, *batch], key=lambda r: r[0])]
        carry = groups.pop()
        yield [row(g) for g in groups]
    if carry:
        yield [row(carry)]


QUESTIONNAIRE_COLUMNS = [
    "participant_code", "questionnaire", "stage_index", "run_id", "condition", "item_id", "answer", "submitted_at",
]  # fmt: skip


def _questionnaire_rows(session: Session, ctx: _Context) -> Iterator[list[list[Any]]]:
    """One row per answered item; run and condition of the assignment it follows, if any."""
    statement = (
        select(
            Participant.code, QuestionnaireResponse.questionnaire, QuestionnaireResponse.stage_index,
            Assignment.run_id, QuestionnaireResponse.answers, QuestionnaireResponse.submitted_at,
        )
        .join(Participant, Participant.id == QuestionnaireResponse.participant_id)
        .outerjoin(Assignment, Assignment.id == QuestionnaireResponse.assignment_id)
        .where(Participant.experiment_id == ctx.experiment.id)
        .order_by(QuestionnaireResponse.id)
    )  # fmt: skip
    for batch in _stream(session, statement):
        rows = []
        for code, questionnaire, stage_index, run_id, answers, submitted_at in batch:
            run = ctx.runs.get(run_id)
            condition = condition_name(run.feedback_kind, run.n_classes) if run is not None else None
            for item_id, answer in (answers or {}).items():
                rows.append(
                    [code, questionnaire, stage_index, run_id, condition, item_id, answer, submitted_at]
                )
        yield rows


RUN_COLUMNS = [
    "run_id", "condition", "feedback_kind", "n_classes", "class_labels", "status", "env_steps", "total_steps",
    "seed", "created_at", "started_at", "finished_at", "labels", "final_reward_accuracy", "final_reward_loss",
    "final_true_episode_return", "error",
]  # fmt: skip


def _final_metrics(session: Session, ctx: _Context, names: Sequence[str]) -> dict[tuple[int, str], float]:
    """Each run's value of each metric at its highest step."""
    ranked = (
        select(
            Metric.run_id, Metric.name, Metric.value,
            func.row_number()
            .over(partition_by=[Metric.run_id, Metric.name], order_by=[Metric.step.desc(), Metric.id.desc()])
            .label("rank"),
        )
        .join(Run, Run.id == Metric.run_id)
        .where(Run.experiment_id == ctx.experiment.id, Metric.name.in_(names))
        .subquery()
    )  # fmt: skip
    rows = session.execute(select(ranked.c.run_id, ranked.c.name, ranked.c.value).where(ranked.c.rank == 1))
    return {(run_id, name): value for run_id, name, value in rows}


def _run_rows(session: Session, ctx: _Context) -> Iterator[list[list[Any]]]:
    names = (MetricName.REWARD_ACCURACY, MetricName.REWARD_LOSS, MetricName.TRUE_EPISODE_RETURN)
    final = _final_metrics(session, ctx, names)
    labels = dict(
        session.execute(
            select(Label.run_id, func.count(Label.id))
            .join(Run, Run.id == Label.run_id)
            .where(Run.experiment_id == ctx.experiment.id, *given())
            .group_by(Label.run_id)
        ).all()
    )
    meaningful = ctx.experiment.ground_truth_meaningful
    rows = []
    for run in sorted(ctx.runs.values(), key=lambda r: r.id):
        rows.append([
            run.id, condition_name(run.feedback_kind, run.n_classes), run.feedback_kind, run.n_classes, run.class_labels, run.status,
            run.env_steps, run.total_steps, run.seed, run.created_at, run.started_at, run.finished_at,
            labels.get(run.id, 0), final.get((run.id, MetricName.REWARD_ACCURACY)),
            final.get((run.id, MetricName.REWARD_LOSS)),
            final.get((run.id, MetricName.TRUE_EPISODE_RETURN)) if meaningful else None, run.error,
        ])  # fmt: skip
    yield rows


METRIC_COLUMNS = ["run_id", "step", "name", "value", "created_at"]


def _metric_rows(session: Session, ctx: _Context) -> Iterator[list[list[Any]]]:
    statement = (
        select(Metric.run_id, Metric.step, Metric.name, Metric.value, Metric.created_at)
        .join(Run, Run.id == Metric.run_id)
        .where(Run.experiment_id == ctx.experiment.id)
        .order_by(Metric.run_id, Metric.step, Metric.id)
    )
    for batch in _stream(session, statement):
        yield [list(r) for r in batch]


# --- CSV and zip writers -------------------------------------------------------------------


def _table(session: Session, ctx: _Context, table: str) -> tuple[list[str], Iterator[list[list[Any]]]]:
    if table == "labels":
        return LABEL_COLUMNS, _label_rows(session, ctx)
    if table == "sessions":
        n = _max_assignments(session, ctx)
        enrolled = enrolment.export_columns(session, experiment_id=ctx.experiment.id)
        return _session_columns(n) + enrolment.ENDING_COLUMNS + enrolled, _session_rows(session, ctx, n, enrolled)
    if table == "questionnaires":
        return QUESTIONNAIRE_COLUMNS, _questionnaire_rows(session, ctx)
    if table == "runs":
        return RUN_COLUMNS, _run_rows(session, ctx)
    if table == "metrics":
        return METRIC_COLUMNS, _metric_rows(session, ctx)
    if table == "consistency":
        enrolled = enrolment.export_columns(session, experiment_id=ctx.experiment.id)
        return CONSISTENCY_COLUMNS + enrolled, _consistency_rows(session, ctx, enrolled)
    raise NotFound(f"unknown table {table!r}; tables: {', '.join(TABLES)}")


CONSISTENCY_COLUMNS = [
    "participant_code", "condition", "condition_number", "run_id", "repeats_shown", "repeats_answered", "pairs", "agreement", "kappa",
    "decisive", "ties", "ties_repeated", "cant_tell", "cant_tell_repeated",
]  # fmt: skip


def _consistency_rows(session: Session, ctx: _Context, enrolled: list[str]) -> Iterator[list[list[Any]]]:
    """One row per participant and condition: repeats and test–retest agreement (app.raters.agreement)."""
    people = {
        pid: (external_id, url_params, declined_at)
        for pid, external_id, url_params, declined_at in session.execute(
            select(Participant.id, Participant.external_id, Participant.url_params, Participant.declined_at).where(
                Participant.experiment_id == ctx.experiment.id
            )
        )
    }
    rows = []
    for c in repeats.consistency_rows(session, experiment_id=ctx.experiment.id):
        a = c.agreement
        external_id, url_params, declined_at = people[c.participant_id]
        rows.append([
            c.participant_code, c.condition, c.position + 1, c.run_id, c.repeats_shown, c.repeats_answered, a.pairs, a.agreement, a.kappa,
            a.decisive, a.ties, a.ties_repeated, a.cant_tell, a.cant_tell_repeated,
            *enrolment.export_values(enrolled, external_id=external_id, url_params=url_params, declined_at=declined_at),
        ])  # fmt: skip
    yield rows


def _csv_chunks(header: list[str], batches: Iterable[list[list[Any]]]) -> Iterator[bytes]:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    for batch in batches:
        writer.writerows([format_value(escape_text(v)) for v in row] for row in batch)
        if buffer.tell():
            yield buffer.getvalue().encode("utf-8")
            buffer.seek(0)
            buffer.truncate()
    if buffer.tell():
        yield buffer.getvalue().encode("utf-8")


def check_export(session: Session, *, experiment_id: int, table: str | None = None) -> Experiment:
    """The experiment, or NotFound; and NotFound for an unknown table. Call before streaming."""
    if table is not None and table not in TABLES:
        raise NotFound(f"unknown table {table!r}; tables: {', '.join(TABLES)}")
    return _context(session, experiment_id).experiment


def iter_csv(
    session: Session, *, experiment_id: int, table: str, now: datetime | None = None
) -> Iterator[bytes]:
    """One table as UTF-8 CSV, in chunks of about CHUNK_ROWS rows, as of `now` (default: now)."""
    ctx = _context(session, experiment_id, now)
    header, batches = _table(session, ctx, table)
    yield from _csv_chunks(header, batches)


class _Pipe(io.RawIOBase):
    """A write-only, non-seekable file whose bytes are collected and handed on by `take`."""

    def __init__(self) -> None:
        super().__init__()
        self._chunks: list[bytes] = []

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        self._chunks.append(bytes(data))
        return len(data)

    def take(self) -> bytes:
        data = b"".join(self._chunks)
        self._chunks.clear()
        return data


def iter_zip(
    session: Session, *, experiment_id: int, now: datetime, tables: Sequence[str] = TABLES
) -> Iterator[bytes]:
    """A zip of every table's CSV (`labels.csv`, ...), written and sent as it is made.

    zipfile writes to a non-seekable stream with data descriptors after each member, so no
    member has to be held in memory or on disk.
    """
    ctx = _context(session, experiment_id, now)
    pipe = _Pipe()
    stamp = now.astimezone(timezone.utc).timetuple()[:6]
    with zipfile.ZipFile(pipe, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for table in tables:
            info = zipfile.ZipInfo(f"{table}.csv", date_time=stamp)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            header, batches = _table(session, ctx, table)
            with archive.open(info, "w") as member:
                for chunk in _csv_chunks(header, batches):
                    member.write(chunk)
                    if data := pipe.take():
                        yield data
            if data := pipe.take():
                yield data
    if data := pipe.take():
        yield data


def filename(experiment: Experiment, what: str, now: datetime) -> str:
    """`rbrl-experiment-3-labels-20240501T100000Z.csv`: ASCII, sortable, says when."""
    return f"rbrl-experiment-{experiment.id}-{what}-{now.astimezone(timezone.utc):%Y%m%dT%H%M%SZ}"

