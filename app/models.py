"""ORM models: the database is the only link between the trainer and the web app.

Data flows one way: the trainer writes segments, clips and queries and reads labels;
the web app serves queries and writes labels.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    false,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def class_count(feedback_kind: str, class_labels: Sequence[str]) -> int | None:
    """A condition's number of classes: its labels, counted, for a rating; None for a preference.
    The one rule: a run's, a condition's, the trainer's and the exports' counts all come from it."""
    return len(class_labels) if feedback_kind == "rating" else None  # app.vocabulary.RATING


class UTCDateTime(TypeDecorator[datetime]):
    """Timezone-aware UTC datetimes on every backend (SQLite has no time zones)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime: pass an aware UTC datetime")
        return value.astimezone(timezone.utc).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=timezone.utc)


class Base(DeclarativeBase):
    pass


class RunStatus(str, enum.Enum):
    waiting = "waiting"  # made for a participant who has not started yet; not claimed
    queued = "queued"
    running = "running"
    done = "done"
    failed = "failed"
    paused = "paused"  # a researcher (or archiving) paused it: not claimed until resumed
    stopped = "stopped"  # a researcher stopped it: final, like done


class RunRequest(str, enum.Enum):
    """What a researcher asked of a running run; its worker honours it at the next rollout end."""

    pause = "pause"
    stop = "stop"


class QueryStatus(str, enum.Enum):
    pending = "pending"  # rendered, waiting for a participant
    served = "served"  # shown to one participant, not yet answered
    answered = "answered"


class Experiment(Base):
    """A task (env and instructions) and the feedback conditions people work in."""

    __tablename__ = "experiment"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    env_id: Mapped[str] = mapped_column(String(100))
    env_kwargs: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    instructions: Mapped[str] = mapped_column(Text, default="")  # Markdown
    # The researcher's own consent text (Markdown): ethics approval, pay, duration, contact. The
    # consent page shows it beside the summary the app writes from the settings.
    consent_text: Mapped[str] = mapped_column(Text, default="", server_default=text("''"))
    # The conditions, e.g. [{"kind": "rating", "class_labels": ["bad", "good"]}, {"kind": "preference"}];
    # validated by app.conditions.Condition. Each run copies one.
    conditions: Mapped[list[dict[str, Any]]] = mapped_column(JSON, default=list)
    # Segment length: seconds of simulated time for people, or steps for synthetic runs.
    segment_seconds: Mapped[float | None] = mapped_column(Float, nullable=True, default=1.5)
    segment_steps: Mapped[int | None] = mapped_column(Integer, nullable=True)
    total_steps: Mapped[int] = mapped_column(Integer, default=4_000_000)
    queue_size: Mapped[int] = mapped_column(Integer, default=10)
    retrain_every: Mapped[int] = mapped_column(Integer, default=10)
    query_selection: Mapped[str] = mapped_column(String(20), default="disagreement")
    # "study": consent, samples, practice, timed conditions, questionnaires, break (paper §6).
    # "open": straight to untimed labelling of one condition (the demo, scripted raters).
    flow: Mapped[str] = mapped_column(String(20), default="study")
    condition_minutes: Mapped[float] = mapped_column(Float, default=30.0)
    break_minutes: Mapped[float] = mapped_column(Float, default=10.0)
    practice_queries: Mapped[int] = mapped_column(Integer, default=3)  # 0: no practice round
    # Questionnaire names (files in app/questionnaires/): after each condition, and at the end.
    questionnaire_after_condition: Mapped[str | None] = mapped_column(String(100), nullable=True, default="nasa-tlx")
    questionnaire_final: Mapped[str | None] = mapped_column(String(100), nullable=True, default="comparison")
    ground_truth_meaningful: Mapped[bool] = mapped_column(Boolean, default=True)
    # Extra trainer settings (seed, PPO hyperparameters): run_settings.run.RunConfig fields, checked by
    # app.experiments.trainer_settings.
    trainer_config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    archived: Mapped[bool] = mapped_column(Boolean, default=False)
    # The researcher who created it (None: made from the shell, or before named accounts).
    created_by_id: Mapped[int | None] = mapped_column(
        ForeignKey("researcher_account.id", name="fk_experiment_created_by_id"), nullable=True
    )

    runs: Mapped[list[Run]] = relationship(back_populates="experiment")
    created_by: Mapped[ResearcherAccount | None] = relationship()
    # Rater consistency (app.raters.repeats): the share of a participant's queries in a
    # condition that re-show a clip they labelled before (0: none), and whether the answers to
    # those repeats also train the reward model (else only the first answer does).
    repeat_share: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    repeats_train: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    # Attention checks (app.raters.attention): the share of a participant's queries in a
    # condition that are checks with a known answer (0: none), and the share of checks passed
    # below which the participant fails them (None: checks are only measured).
    attention_share: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    attention_min_pass_rate: Mapped[float | None] = mapped_column(Float, nullable=True)
    # Clips from an existing Minari dataset instead of a live run (app.experiments.dataset_source):
    # its folder or its id in the local Minari root. The trainer renders the dataset's segments
    # and trains no policy (trainer.dataset_run). None: the trainer's own runs.
    source_dataset: Mapped[str | None] = mapped_column(String(1000), nullable=True)


class SampleVideo(Base):
    """A video of desired or undesired behaviour shown before labelling starts."""

    __tablename__ = "sample_video"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id"), index=True)
    desired: Mapped[bool] = mapped_column(Boolean)
    caption: Mapped[str] = mapped_column(String(500), default="")
    video: Mapped[bytes] = mapped_column(LargeBinary)
    mime_type: Mapped[str] = mapped_column(String(50), default="video/mp4")
    segment_id: Mapped[int | None] = mapped_column(ForeignKey("segment.id"), nullable=True)  # if rendered from one
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Run(Base):
    """One trainer run of one experiment condition."""

    __tablename__ = "run"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id"), index=True)
    # The condition, copied from the experiment when the run is made: a rating's classes are its
    # labels, worst first (`n_classes` counts them); a preference has none.
    feedback_kind: Mapped[str] = mapped_column(String(20))
    class_labels: Mapped[list[str]] = mapped_column(JSON, default=list)
    status: Mapped[str] = mapped_column(String(20), default=RunStatus.queued.value, index=True)
    worker_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    env_steps: Mapped[int] = mapped_column(Integer, default=0)
    total_steps: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    # A RunRequest for the worker holding it (None: none); cleared when the worker lets it go.
    requested: Mapped[str | None] = mapped_column(String(20), nullable=True)
    # Who paused it (app.runs.service): "researcher" or "archive" (unarchiving resumes these).
    paused_by: Mapped[str | None] = mapped_column(String(20), nullable=True)

    experiment: Mapped[Experiment] = relationship(back_populates="runs")

    @property
    def n_classes(self) -> int | None:
        return class_count(self.feedback_kind, self.class_labels or [])


class Segment(Base):
    """A stretch of the agent's own behaviour: what it saw, did, and the states to re-render it."""

    __tablename__ = "segment"

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("run.id"), index=True)
    # The env steps the run's envs had made when the segment ended: PPO's count, and past the
    # run's total steps for clips served after PPO's last step (trainer.worker.serve_past_budget).
    env_step: Mapped[int] = mapped_column(Integer)
    n_steps: Mapped[int] = mapped_column(Integer)
    # "query": cut from training to ask people about; "final": the finished policy, for researchers.
    purpose: Mapped[str] = mapped_column(String(20), default="query")
    # .npy bytes: observations (T, obs_dim), actions (T, act_dim), qpos (T, nq), qvel (T, nv)
    observations: Mapped[bytes] = mapped_column(LargeBinary)
    actions: Mapped[bytes] = mapped_column(LargeBinary)
    qpos: Mapped[bytes] = mapped_column(LargeBinary)
    qvel: Mapped[bytes] = mapped_column(LargeBinary)
    true_return: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Clip(Base):
    """The encoded video of one segment."""

    __tablename__ = "clip"

    id: Mapped[int] = mapped_column(primary_key=True)
    segment_id: Mapped[int] = mapped_column(ForeignKey("segment.id"), index=True)
    video: Mapped[bytes] = mapped_column(LargeBinary)
    mime_type: Mapped[str] = mapped_column(String(50), default="video/mp4")
    fps: Mapped[float] = mapped_column(Float)
    n_frames: Mapped[int] = mapped_column(Integer)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    segment: Mapped[Segment] = relationship()


class Participant(Base):
    __tablename__ = "participant"
    __table_args__ = (UniqueConstraint("experiment_id", "external_id", name="uq_participant_external_id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    token: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    code: Mapped[str] = mapped_column(String(16), unique=True)  # short, for the researcher to read out
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id"), index=True)
    # Where the participant is in the flow (see app.participants.flow) and since when.
    stage_index: Mapped[int] = mapped_column(Integer, default=0)
    stage_started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # Self-enrolled through the experiment's link (app.enrolment.service): the recruiting
    # platform's id for them (e.g. PROLIFIC_PID) and the URL parameters it sent; None when
    # added by the researcher. One participant per external id: the constraint settles races.
    external_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    url_params: Mapped[dict[str, str] | None] = mapped_column(JSON, nullable=True)
    declined_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)  # declined consent
    # Waited longer than the link's max_wait_minutes for clips before labelling anything
    # (app.participants.admission): sent to the end with the "study is full right now" code.
    turned_away_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    # The code their last page showed and which ending it was (app.enrolment.codes), stored when
    # they reach that page, so that a later change of the link's codes does not rewrite it.
    code_shown: Mapped[str | None] = mapped_column(String(100), nullable=True)
    code_kind: Mapped[str | None] = mapped_column(String(20), nullable=True)
    # Every platform session id they arrived with (Prolific's SESSION_ID, MTurk's assignmentId),
    # first arrival first: a second device or a retaken submission adds its own.
    session_ids: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)

    experiment: Mapped[Experiment] = relationship()
    assignments: Mapped[list[Assignment]] = relationship(
        back_populates="participant", order_by="Assignment.position"
    )


class Assignment(Base):
    """One participant's turn at one condition: the run they label for, and its time window."""

    __tablename__ = "assignment"
    __table_args__ = (UniqueConstraint("participant_id", "position", name="uq_assignment_position"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participant.id"), index=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("run.id"), index=True)
    position: Mapped[int] = mapped_column(Integer)  # order in the participant's flow
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    ends_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)  # None: untimed
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    # The clock counts only time with a clip on offer (app.vocabulary.active_time): seconds the
    # condition stood still for want of clips, and since when it stands still now (None: running).
    # Each finished pause moves ends_at on by its length.
    paused_s: Mapped[float] = mapped_column(Float, default=0.0, server_default=text("0"))
    paused_since: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    pauses: Mapped[int] = mapped_column(Integer, default=0, server_default=text("0"))
    # Why the timed condition ended before its time, an app.vocabulary.EarlyEnd value (None: it ran
    # its time, or goes on); set by app.participants.clock.cut_short.
    ended_early: Mapped[str | None] = mapped_column(String(20), nullable=True)

    participant: Mapped[Participant] = relationship(back_populates="assignments")
    run: Mapped[Run] = relationship()


class Query(Base):
    """What a participant is asked: one clip to rate, or two clips to compare."""

    __tablename__ = "query"
    __table_args__ = (
        # The hot lookups: a run's pending queue, and what is served to one participant.
        Index("ix_query_run_status", "run_id", "status"),
        Index("ix_query_participant_status", "participant_id", "status"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("run.id"), index=True)
    kind: Mapped[str] = mapped_column(String(20))
    status: Mapped[str] = mapped_column(String(20), default=QueryStatus.pending.value, index=True)
    clip_a_id: Mapped[int] = mapped_column(ForeignKey("clip.id"))
    clip_b_id: Mapped[int | None] = mapped_column(ForeignKey("clip.id"), nullable=True)
    # Selection score when queued (e.g. ensemble disagreement), for analysis.
    score: Mapped[float | None] = mapped_column(Float, nullable=True)
    participant_id: Mapped[int | None] = mapped_column(ForeignKey("participant.id"), nullable=True)
    # Among the queries served to one participant, the lowest is on screen now and the next
    # one is preloaded by the page; an undone query goes to the front.
    serve_order: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # Server time when the query came on screen (when it became the participant's current one).
    shown_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    # A repeat (rater consistency): made by the web app for the same participant, with the clips
    # of an earlier query of theirs; it repeats that query's standing label.
    repeat_of_query_id: Mapped[int | None] = mapped_column(
        ForeignKey("query.id", name="fk_query_repeat_of_query_id"), nullable=True
    )
    # An attention check (app.raters.attention): made by the web app for one participant, with
    # the check's clips; its label has a known right answer and never trains or counts.
    attention_check_id: Mapped[int | None] = mapped_column(
        ForeignKey("attention_check.id", name="fk_query_attention_check_id"), nullable=True
    )

    clip_a: Mapped[Clip] = relationship(foreign_keys=[clip_a_id])
    clip_b: Mapped[Clip | None] = relationship(foreign_keys=[clip_b_id])


class Label(Base):
    """One answer from one participant. Never deleted: an undo only marks it."""

    __tablename__ = "label"
    __table_args__ = (UniqueConstraint("participant_id", "client_id", name="uq_label_client_id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    client_id: Mapped[str] = mapped_column(String(64))
    query_id: Mapped[int] = mapped_column(ForeignKey("query.id"), index=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participant.id"), index=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("run.id"), index=True)
    rating: Mapped[int | None] = mapped_column(Integer, nullable=True)
    preference: Mapped[float | None] = mapped_column(Float, nullable=True)  # 0 first, 1 second, 0.5 equal
    cant_tell: Mapped[bool] = mapped_column(Boolean, default=False)  # stored, never trained on
    skipped: Mapped[bool] = mapped_column(Boolean, default=False)
    practice: Mapped[bool] = mapped_column(Boolean, default=False)
    shown_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)  # server, when served
    client_shown_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)  # client play start
    answered_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)  # server, when received
    response_ms: Mapped[float | None] = mapped_column(Float, nullable=True)
    undone_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True, index=True)
    # The answer to an attention check (its query's attention_check_id): kept apart from the
    # labels by app.vocabulary, so it never trains the reward model nor counts as a label given.
    attention_check: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())

    query: Mapped[Query] = relationship()


class EnrolmentLink(Base):
    """An experiment's self-enrolment link for recruiting platforms: /join/{slug}.

    `enrolled` counts the places taken (arrivals through the link who did not decline
    consent); a conditional UPDATE of it is what holds the cap under concurrent arrivals.
    """

    __tablename__ = "enrolment_link"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id"), unique=True)
    slug: Mapped[str] = mapped_column(String(64), unique=True)
    is_open: Mapped[bool] = mapped_column(Boolean, default=True)
    cap: Mapped[int] = mapped_column(Integer)
    enrolled: Mapped[int] = mapped_column(Integer, default=0)
    # URL parameter names to store; the first identifies the participant (e.g. PROLIFIC_PID).
    parameters: Mapped[list[str]] = mapped_column(JSON, default=list)
    # The recruiting platform the link is for ("prolific", "mturk"; "": not said). A Prolific
    # link takes only ids in Prolific's format, compared without regard to case.
    platform: Mapped[str] = mapped_column(String(20), default="", server_default=text("''"))
    # Where the thanks page sends people, "{code}" replaced by their code; None: no redirect.
    completion_url: Mapped[str | None] = mapped_column(String(2000), nullable=True)
    completion_code: Mapped[str] = mapped_column(String(100), default="")
    declined_code: Mapped[str] = mapped_column(String(100), default="")  # for who declines consent
    # For who fails the attention checks (app.raters.attention); empty: the completion code.
    failed_check_code: Mapped[str] = mapped_column(String(100), default="", server_default=text("''"))
    # Over capacity (no clips for them within max_wait_minutes, before their first label): this
    # code ("study is full right now"); empty: the declined code.
    full_code: Mapped[str] = mapped_column(String(100), default="", server_default=text("''"))
    max_wait_minutes: Mapped[float] = mapped_column(Float, default=10.0, server_default=text("10"))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ClassAnchor(Base):
    """An example clip of one rating class ("this is *very bad*"), shown in the sample-videos stage
    and on the rating page's key (app.raters.anchors). The video is a copy: of a clip the trainer
    rendered (`clip_id` says which) or of an uploaded MP4."""

    __tablename__ = "class_anchor"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id"), index=True)
    condition: Mapped[str] = mapped_column(String(50))  # a rating condition's name, e.g. "rating-4"
    class_index: Mapped[int] = mapped_column(Integer)  # 0 = the worst class
    caption: Mapped[str] = mapped_column(String(500), default="")
    video: Mapped[bytes] = mapped_column(LargeBinary)
    mime_type: Mapped[str] = mapped_column(String(50), default="video/mp4")
    clip_id: Mapped[int | None] = mapped_column(ForeignKey("clip.id"), nullable=True)  # if copied from one
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class AttentionCheck(Base):
    """A clip with a known answer (app.raters.attention): in a rating condition it must be rated
    in `expected_class`; in a preference condition `clip_id` must be preferred to `other_clip_id`."""

    __tablename__ = "attention_check"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id"), index=True)
    condition: Mapped[str] = mapped_column(String(50))  # a condition's name: "rating-4", "preference"
    clip_id: Mapped[int] = mapped_column(ForeignKey("clip.id"))
    other_clip_id: Mapped[int | None] = mapped_column(ForeignKey("clip.id"), nullable=True)  # preference
    expected_class: Mapped[int | None] = mapped_column(Integer, nullable=True)  # rating
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class QuestionnaireResponse(Base):
    """A participant's answers to one questionnaire, after one condition or at the end."""

    __tablename__ = "questionnaire_response"
    __table_args__ = (UniqueConstraint("participant_id", "stage_index", name="uq_response_stage"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participant.id"), index=True)
    questionnaire: Mapped[str] = mapped_column(String(100))
    stage_index: Mapped[int] = mapped_column(Integer)
    assignment_id: Mapped[int | None] = mapped_column(ForeignKey("assignment.id"), nullable=True)
    answers: Mapped[dict[str, Any]] = mapped_column(JSON)  # item id -> answer
    submitted_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ResearcherAccount(Base):
    """A researcher login. The password is stored as a scrypt hash, never in clear."""

    __tablename__ = "researcher_account"

    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(String(100), unique=True)
    password_hash: Mapped[str] = mapped_column(String(500))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # A disabled account cannot log in and has no live sessions; its history stays attributed.
    disabled_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class ResearcherSession(Base):
    """One login, revocable on the server. The cookie carries a random id; only its SHA-256 is
    stored, so a copy of the database cannot be replayed as cookies."""

    __tablename__ = "researcher_session"

    id: Mapped[int] = mapped_column(primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    account_id: Mapped[int] = mapped_column(ForeignKey("researcher_account.id"), index=True)
    address: Mapped[str] = mapped_column(String(100), default="")  # the client's address at login
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    last_seen_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    end_reason: Mapped[str | None] = mapped_column(String(20), nullable=True)  # logout, everywhere, password, ...

    account: Mapped[ResearcherAccount] = relationship()


class LoginThrottle(Base):
    """Failed-login counters, shared by every web process: one row per limited key (an
    account and address, an address, an account). See app.accounts.login_limit."""

    __tablename__ = "login_throttle"

    key: Mapped[str] = mapped_column(String(300), primary_key=True)
    failures: Mapped[int] = mapped_column(Integer, default=0)  # attempts in the window not known to succeed
    window_started_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    blocked_until: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    strikes: Mapped[int] = mapped_column(Integer, default=0)  # blocks in a row: the back-off doubles each
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)


class ExportRecord(Base):
    """Who exported what from which experiment, and when (shown on the experiment's page)."""

    __tablename__ = "export_log"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id"), index=True)
    researcher_id: Mapped[int | None] = mapped_column(ForeignKey("researcher_account.id"), nullable=True)
    what: Mapped[str] = mapped_column(String(50))  # a table's name, or "zip"
    exported_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    researcher: Mapped[ResearcherAccount | None] = relationship()


class ServerSecret(Base):
    """Secrets shared by every web process (e.g. the cookie signing key), made on first start."""

    __tablename__ = "server_secret"

    name: Mapped[str] = mapped_column(String(100), primary_key=True)
    value: Mapped[str] = mapped_column(String(500))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Metric(Base):
    __tablename__ = "metric"

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("run.id"), index=True)
    step: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(100), index=True)
    value: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class CheckpointStore(str, enum.Enum):
    """Where a checkpoint's bytes live (setting CHECKPOINT_STORE, docs in docs/scaling.md)."""

    database = "database"  # chunks in checkpoint_chunk: any worker on any host can resume
    directory = "directory"  # files under the saving worker's DATA_DIR: that host only


class Checkpoint(Base):
    """A saved reward model (and policy) version of a run.

    Only the newest few versions of a run keep their bytes (CHECKPOINT_KEEP); older rows keep
    their metadata (steps, labels) and get `pruned_at`.
    """

    __tablename__ = "checkpoint"
    __table_args__ = (UniqueConstraint("run_id", "version", name="uq_checkpoint_version"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("run.id"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    store: Mapped[str] = mapped_column(String(20), default=CheckpointStore.directory.value, server_default="directory")
    # The folder, in the directory store; None in the database store.
    path: Mapped[str | None] = mapped_column(String(500), nullable=True)
    # The packed checkpoint (a tar of its files) in the database store: its size and SHA-256.
    size_bytes: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    pruned_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    env_steps: Mapped[int] = mapped_column(Integer)
    n_labels: Mapped[int] = mapped_column(Integer)
    # Exactly which labels this reward model was trained on.
    label_ids: Mapped[list[int]] = mapped_column(JSON, default=list)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class CheckpointChunk(Base):
    """One piece of a database-stored checkpoint, in order of `seq`: pieces keep each row and
    each read small (a checkpoint is several MB, mostly the candidate pool)."""

    __tablename__ = "checkpoint_chunk"
    __table_args__ = (UniqueConstraint("checkpoint_id", "seq", name="uq_checkpoint_chunk_seq"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    checkpoint_id: Mapped[int] = mapped_column(ForeignKey("checkpoint.id"), index=True)
    seq: Mapped[int] = mapped_column(Integer)
    data: Mapped[bytes] = mapped_column(LargeBinary)


class WorkerHeartbeat(Base):
    """A trainer worker's latest sign of life, written by trainer.worker.work every `beat_s` while
    it polls and trains (a thread of its own, so a long rollout does not make it look dead).
    The run's lease says who owns a run; this says which workers exist and what they do now."""

    __tablename__ = "worker_heartbeat"

    worker_id: Mapped[str] = mapped_column(String(200), primary_key=True)  # host:pid
    run_id: Mapped[int | None] = mapped_column(ForeignKey("run.id"), nullable=True)  # None: polling
    beat_s: Mapped[float] = mapped_column(Float)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    seen_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)
    stopped_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)  # stopped cleanly
