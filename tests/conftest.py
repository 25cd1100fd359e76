"""Shared fixtures: a migrated temporary SQLite database, the app, real rendered clips.

MUJOCO_GL must be set before anything imports mujoco.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import functools  # noqa: E402
import shutil  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from datetime import datetime  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import uvicorn  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402
from sqlalchemy import select  # noqa: E402
from sqlalchemy.orm import Session, sessionmaker  # noqa: E402

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions  # noqa: E402
from app.accounts.auth import USERNAME  # noqa: E402
from app.accounts.passwords import hash_password  # noqa: E402
from app.db import make_engine, make_session_factory  # noqa: E402
from app.experiments.records import assign, create_participant, create_run  # noqa: E402
from app.main import create_app  # noqa: E402
from app.migrate import upgrade  # noqa: E402
from app.models import Experiment, Participant, ResearcherAccount, Run, utcnow  # noqa: E402
from app.settings import Settings  # noqa: E402
from research.harness import free_port, memory_dir, record_segment  # noqa: E402,F401  (tests import them from here)
from research.postgres import PostgresServer  # noqa: E402
from run_settings.sections import RenderConfig  # noqa: E402
from trainer import store  # noqa: E402
from trainer.rl.envs import route_mujoco_warnings  # noqa: E402
from trainer.rl.render import EncodedClip, SegmentRenderer  # noqa: E402
from trainer.rl.segments import SegmentData  # noqa: E402

CLASSES = ["very bad", "bad", "good", "very good"]
PASSWORD = "correct horse battery staple"
# A run's clips in a test that does not look at them: the same pipeline as a study's, with fewer
# pixels for llvmpipe to draw (256 x 256 clips were a tenth of a worker test's CPU).
SMALL_CLIPS = {"width": 64, "height": 48}
# PPO's update in a run under test whose subject is not the update: SB3's own, eager. The compiled
# update is the worker's default, tested in tests/trainer/rl/test_ppo_update.py and end to end in
# tests/integration/test_core_loop.py; compiling it cost each worker process seconds here, and
# about 20 s more for each new shape on a cold cache.
EAGER_PPO = {"compile_loss": False}

route_mujoco_warnings()


def pytest_configure(config: pytest.Config) -> None:
    """The tests' temporary files in memory where there is room (`memory_dir`); each passed
    test's are deleted after it (`tmp_path_retention_policy` in pyproject.toml), a failed one's kept."""
    if "PYTEST_DEBUG_TEMPROOT" not in os.environ and (root := memory_dir()) is not None:
        os.environ["PYTEST_DEBUG_TEMPROOT"] = root


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A module whose tests share a module-scoped fixture (a quick grid, a labelled study, a
    browser) runs on one xdist worker (`--dist loadgroup`): split over two, each built it."""
    for item in items:
        definitions = getattr(item, "_fixtureinfo", None)
        if definitions is None:
            continue
        if any(d.scope == "module" for defs in definitions.name2fixturedefs.values() for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    server = PostgresServer(port=free_port())
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="session")
def postgres_template(postgres_server: PostgresServer) -> str:
    """A database migrated once, copied for each test (much faster than migrating each)."""
    url = postgres_server.create_database()
    upgrade(url)
    return url.rsplit("/", 1)[1]


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A SQLite database migrated once, copied for each test: a migration costs 0.3-0.5 s here,
    a copy under a millisecond."""
    path = tmp_path_factory.mktemp("sqlite-template") / "rbrl.db"
    upgrade(f"sqlite:///{path}")
    return path


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request: pytest.FixtureRequest) -> str:
    """Every database test runs on both supported engines. A module that needs one only says
    `pytestmark = pytest.mark.parametrize("backend", ["sqlite"], indirect=True)`."""
    return str(request.param)


@pytest.fixture
def unmigrated_database_url(tmp_path: Path, backend: str, request: pytest.FixtureRequest) -> Iterator[str]:
    """An empty database of the test's backend, for a migration test to upgrade step by step."""
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path / 'm.db'}"
        return
    server: PostgresServer = request.getfixturevalue("postgres_server")
    url = server.create_database()
    yield url
    server.drop_database(url)


@pytest.fixture
def settings(tmp_path: Path, backend: str, request: pytest.FixtureRequest) -> Iterator[Settings]:
    if backend == "sqlite":
        shutil.copyfile(request.getfixturevalue("sqlite_template"), tmp_path / "rbrl.db")
        yield Settings(database_url=f"sqlite:///{tmp_path / 'rbrl.db'}", data_dir=tmp_path / "data")
        return
    # Each test's copy is dropped after it: hundreds of them would fill the memory the cluster lives in.
    server: PostgresServer = request.getfixturevalue("postgres_server")
    database_url = server.create_database(request.getfixturevalue("postgres_template"))
    yield Settings(database_url=database_url, data_dir=tmp_path / "data")
    server.drop_database(database_url)


@pytest.fixture
def session_factory(settings: Settings) -> Iterator[sessionmaker[Session]]:
    engine = make_engine(settings.database_url)
    yield make_session_factory(engine)
    engine.dispose()


@functools.cache
def _test_password_hash() -> str:
    # Made once a process: scrypt costs tens of milliseconds by design, and most tests need it.
    return hash_password(PASSWORD)


def store_test_password(session: Session) -> None:
    """The researcher account, with PASSWORD (commits). Its sessions are left as they are."""
    account = session.scalar(select(ResearcherAccount).where(ResearcherAccount.username == USERNAME))
    if account is None:
        session.add(ResearcherAccount(username=USERNAME, password_hash=_test_password_hash()))
    else:
        account.password_hash = _test_password_hash()
    session.commit()


@pytest.fixture
def client(settings: Settings, session_factory: sessionmaker[Session]) -> Iterator[TestClient]:
    """The app's TestClient, not logged in, on a database whose researcher account has PASSWORD
    (so the app makes none with a generated password; the first start is tested on its own)."""
    with session_factory() as session:
        store_test_password(session)
    app = create_app(settings)
    with TestClient(app) as test_client:
        yield test_client
    app.state.engine.dispose()


@pytest.fixture
def torch_defaults() -> Iterator[None]:
    """Put torch's process-wide settings (threads, distribution checks, compile threads) back
    after a test that changes them, as `trainer.rl.ppo.use_torch_settings` does."""
    import torch
    import torch._inductor.config as inductor_config

    threads, checks = torch.get_num_threads(), torch.distributions.Distribution._validate_args
    compile_threads = inductor_config.compile_threads
    yield
    torch.set_num_threads(threads)
    torch.distributions.Distribution.set_default_validate_args(checks)
    inductor_config.compile_threads = compile_threads


@pytest.fixture(scope="session")
def real_segment() -> SegmentData:
    return record_segment()


@pytest.fixture(scope="session")
def real_clip(real_segment: SegmentData) -> EncodedClip:
    with SegmentRenderer("HalfCheetah-v5", {}, RenderConfig()) as renderer:
        return renderer.render_clip(real_segment.qpos, real_segment.qvel)


@dataclass(frozen=True)
class Study:
    experiment_id: int
    run_id: int
    token: str
    other_token: str
    query_ids: list[int]


def add_rating_queries(
    session: Session, *, run_id: int, segment: SegmentData, clip: EncodedClip, n: int
) -> list[int]:
    ids = []
    for _ in range(n):
        seg = store.save_segment(session, run_id=run_id, segment=segment)
        clip_row = store.save_clip(session, segment_id=seg.id, clip=clip)
        ids.append(store.enqueue_query(session, run_id=run_id, kind="rating", clip_a_id=clip_row.id, score=0.0).id)
    session.commit()
    return ids


def add_preference_queries(
    session: Session, *, run_id: int, segment: SegmentData, clip: EncodedClip, n: int
) -> list[int]:
    ids = []
    for _ in range(n):
        clips = []
        for _side in range(2):
            seg = store.save_segment(session, run_id=run_id, segment=segment)
            clips.append(store.save_clip(session, segment_id=seg.id, clip=clip).id)
        query = store.enqueue_query(
            session, run_id=run_id, kind="preference", clip_a_id=clips[0], clip_b_id=clips[1], score=0.0
        )
        ids.append(query.id)
    session.commit()
    return ids


def assign_conditions(
    session: Session,
    *,
    experiment: Experiment,
    participant: Participant,
    conditions: list[RatingCondition | PreferenceCondition],
    segment: SegmentData,
    clip: EncodedClip,
    n_queries: int,
) -> list[Run]:
    """One run per condition, assigned to `participant` in that order, each with queued queries."""
    runs = []
    for position, condition in enumerate(conditions):
        run = create_run(session, experiment=experiment, condition=condition)
        assign(session, participant=participant, run=run, position=position)
        add = add_rating_queries if condition.kind == "rating" else add_preference_queries
        add(session, run_id=run.id, segment=segment, clip=clip, n=n_queries)
        runs.append(run)
    return runs


def make_study(
    session_factory: sessionmaker[Session],
    *,
    condition: RatingCondition | PreferenceCondition,
    segment: SegmentData,
    clip: EncodedClip,
    n_queries: int = 5,
    ends_at: datetime | None = None,
) -> Study:
    """An experiment with one condition, one run, two participants labelling it, and queued queries."""
    with session_factory() as session:
        experiment = Experiment(
            name="test", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions([condition]), flow="open",
            segment_seconds=1.5, total_steps=10_000,
        )
        session.add(experiment)
        session.flush()
        run = create_run(session, experiment=experiment, condition=condition)
        tokens = []
        for _ in range(2):
            participant = create_participant(session, experiment=experiment)
            assign(session, participant=participant, run=run, position=0, started_at=utcnow(), ends_at=ends_at)
            tokens.append(participant.token)
        add = add_rating_queries if condition.kind == "rating" else add_preference_queries
        query_ids = add(session, run_id=run.id, segment=segment, clip=clip, n=n_queries)
        return Study(experiment.id, run.id, tokens[0], tokens[1], query_ids)


@pytest.fixture
def study(session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip) -> Study:
    """A rating experiment with 4 classes, one run, two participants and 5 queued queries."""
    return make_study(
        session_factory, condition=RatingCondition(n_classes=4, class_labels=tuple(CLASSES)),
        segment=real_segment, clip=real_clip,
    )


@pytest.fixture
def preference_study(
    session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> Study:
    """A preference experiment: one run, two participants and 5 queued two-clip queries."""
    return make_study(session_factory, condition=PreferenceCondition(), segment=real_segment, clip=real_clip)


@pytest.fixture
def live_server(settings: Settings) -> Iterator[str]:
    """The real app under uvicorn on a loopback port, in a thread; yields its base URL."""
    port = free_port()
    app = create_app(settings.model_copy(update={"port": port}))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=10)
    app.state.engine.dispose()
