"""Load: N scripted participants labelling as fast as the clips allow, against a live server.

    python -m benchmarks.load [--participants 20] [--seconds 30] [--database sqlite|postgresql]
                              [--watch-seconds S | --no-watch] [--workers N] [--no-trainer]

The web app runs as its own uvicorn process (or `--workers` processes) on loopback, with a
trainer worker training a run beside it. Queries are queued before the start (one real
rendered clip, shared by every query), so the figure is the web app's, not the renderer's.

Each participant is timed in a study-flow condition (the server's condition timer is
checked on every label) and loops as the page does: a clip comes on screen, plays for its
length (`--watch-seconds`, by default the rendered clip's play time: frames / fps), then the
label is POSTed and the next query fetched (submit-then-next, timed on the client). The page
preloads the upcoming query and shows it at the moment of the answer, so the next clip's
watch starts then, not when the GET returns. Participants start spread over one clip length,
as people do; `--no-watch` drops the pause (back-to-back, a saturation figure).

Each participant is one `research.participant_client.ParticipantClient` (its own connection,
like one browser each) in its own thread, with no repeats: a refusal or a lost connection is
an error of the run. Baseline, in the same run under the same load: each participant GETs a static file from the
same server once per query, while its clip plays. At the end every acknowledged label id is
looked up in the database: labels stored vs acknowledged must match exactly.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import httpx

from benchmarks.common import wait_for_web_app
from research.harness import free_port, record_segment
from research.participant_client import ParticipantApiError, ParticipantClient

ROOT = Path(__file__).resolve().parent.parent
STATIC = "/static/style.css"


@dataclass
class Tally:
    latencies_ms: list[float] = field(default_factory=list)
    baseline_ms: list[float] = field(default_factory=list)
    acknowledged: set[str] = field(default_factory=set)
    errors: list[str] = field(default_factory=list)
    empty: int = 0  # 204s: no query ready


@dataclass
class Result:
    """One run's figures, as printed and as written by --json."""

    started_utc: str
    database: str
    workers: int
    participants: int
    seconds: float
    watch_s: float
    trainer: bool
    load_start: tuple[float, float, float]
    load_end: tuple[float, float, float]
    labels: int
    labels_per_s: float
    p50_ms: float
    p95_ms: float
    p99_ms: float
    max_ms: float
    baseline_p50_ms: float
    baseline_p95_ms: float
    baseline_p99_ms: float
    errors: int
    first_error: str | None
    acknowledged: int
    stored_with_those_ids: int
    rows_total: int
    empty_responses: int
    web_cpu_ms_per_label: float | None
    cpu_s: dict[str, float]
    trainer_env_steps: int | None

    @property
    def intact(self) -> bool:
        return self.acknowledged == self.stored_with_those_ids == self.rows_total


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100 * (len(ordered) - 1))))]


def participant(
    client: ParticipantClient, *, deadline: float, watch_s: float, start_delay: float, tally: Tally
) -> None:
    try:
        _participant(client, deadline=deadline, watch_s=watch_s, start_delay=start_delay, tally=tally)
    except ParticipantApiError as exc:  # a refusal: the figure would not be the server's normal work
        tally.errors.append(f"{exc.status} {exc.code}: {exc}"[:300])
    except httpx.HTTPError as exc:  # a timeout (a hung server) or a dropped connection
        tally.errors.append(f"{type(exc).__name__}: {exc}")


def _participant(
    client: ParticipantClient, *, deadline: float, watch_s: float, start_delay: float, tally: Tally
) -> None:
    time.sleep(start_delay)
    query = client.next()
    on_screen = time.monotonic()
    while True:
        if query is None:
            tally.empty += 1
            time.sleep(client.retry_after_s)
            if time.monotonic() >= deadline:
                return
            query = client.next()
            on_screen = time.monotonic()
            continue
        b0 = time.perf_counter()  # the baseline, while the clip plays
        static = client.http.get(client.base + STATIC)
        tally.baseline_ms.append((time.perf_counter() - b0) * 1000)
        if static.status_code != 200:
            tally.errors.append(f"static {static.status_code}")
        wait = on_screen + watch_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)  # nobody can judge a clip before it has played
        if time.monotonic() >= deadline:
            return
        answered = time.monotonic()
        started = time.perf_counter()
        posted = client.label(query, 1, response_ms=(answered - on_screen) * 1000)
        upcoming = client.next()
        tally.latencies_ms.append((time.perf_counter() - started) * 1000)
        if posted.stored and posted.client_id is not None:
            tally.acknowledged.add(posted.client_id)
        else:
            tally.errors.append(f"label 409 {posted.code}")
        preloaded = upcoming is not None and upcoming.query_id == query.upcoming_query_id
        # The page swaps the preloaded clip in at the answer; otherwise it shows when it arrives.
        on_screen = answered if preloaded else time.monotonic()
        query = upcoming


def drive(base_url: str, tokens: list[str], seconds: float, watch_s: float) -> Tally:
    tally = Tally()
    spread = watch_s / len(tokens)
    # One client (one connection) per participant, like one browser each, each in its own
    # thread. No repeats: a refused or failed request is an error of the run, not hidden.
    clients = [ParticipantClient(f"{base_url}/p/{token}", timeout_s=30, backoff_s=()) for token in tokens]
    try:
        deadline = time.monotonic() + seconds  # after making the clients (each loads the CA certificates)
        threads = [
            threading.Thread(
                target=participant, args=(client,), daemon=True,
                kwargs={"deadline": deadline, "watch_s": watch_s, "start_delay": i * spread, "tally": tally},
            )
            for i, client in enumerate(clients)
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=max(0.0, deadline - time.monotonic()) + 60)
    finally:
        for client in clients:
            client.close()
    return tally


def setup(database_url: str, n_participants: int, queries_per_participant: int) -> tuple[list[str], int, int, float]:
    """A study whose participants are all in a timed condition of one run, with its queries
    queued; a second run for the trainer to train. Returns (tokens, labelled run, trained
    run, the clip's play time in seconds)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from sqlalchemy import insert

    from app.conditions import RatingCondition, dump_conditions
    from app.db import make_engine, make_session_factory
    from app.experiments.records import assign, create_participant, create_run
    from app.migrate import upgrade
    from app.models import Experiment, Query, QueryStatus, utcnow
    from app.participants.flow import stages_for
    from run_settings.sections import RenderConfig
    from trainer import store
    from trainer.rl.render import SegmentRenderer

    upgrade(database_url)
    segment = record_segment()
    with SegmentRenderer("HalfCheetah-v5", {}, RenderConfig()) as renderer:
        clip = renderer.render_clip(segment.qpos, segment.qvel)
    engine = make_engine(database_url)
    with make_session_factory(engine)() as session:
        condition = RatingCondition(n_classes=4)
        experiment = Experiment(name="load", env_id="HalfCheetah-v5", flow="study", practice_queries=0,
                                condition_minutes=60.0, conditions=dump_conditions([condition]),
                                total_steps=10_000_000)
        session.add(experiment)
        session.flush()
        labelled = create_run(session, experiment=experiment, condition=condition)
        labelled.status = "done"  # its queries are pre-made; the trainer trains the other run
        trained = create_run(session, experiment=experiment, condition=condition)
        condition_stage = next(s.index for s in stages_for(experiment, 1) if s.kind == "condition")
        now = utcnow()
        tokens = []
        for _ in range(n_participants):
            p = create_participant(session, experiment=experiment)
            p.stage_index, p.stage_started_at = condition_stage, now
            assign(session, participant=p, run=labelled, position=0, started_at=now,
                   ends_at=now + dt.timedelta(minutes=experiment.condition_minutes))
            tokens.append(p.token)
        # One segment and clip for every query: the query table has its full size, the file stays small.
        clip_id = store.save_clip(session, segment_id=store.save_segment(session, run_id=labelled.id, segment=segment).id,
                                  clip=clip).id
        session.execute(insert(Query), [
            {"run_id": labelled.id, "kind": "rating", "clip_a_id": clip_id, "score": 0.0,
             "status": QueryStatus.pending.value, "created_at": now}
            for _ in range(n_participants * queries_per_participant)
        ])
        session.commit()
        ids = labelled.id, trained.id
    engine.dispose()
    return tokens, ids[0], ids[1], clip.n_frames / clip.fps


def stored_labels(database_url: str, ids: set[str], trained_run: int) -> tuple[int, int, int | None]:
    """(rows whose client id was acknowledged, all label rows, the trained run's env steps)."""
    from sqlalchemy import func, select

    from app.db import make_engine, make_session_factory
    from app.models import Label, Run

    engine = make_engine(database_url)
    with make_session_factory(engine)() as session:
        client_ids = session.scalars(select(Label.client_id)).all()
        total = session.scalar(select(func.count(Label.id))) or 0
        run = session.get(Run, trained_run)
        steps = run.env_steps if run is not None else None
    engine.dispose()
    return sum(1 for c in client_ids if c in ids), int(total), steps


def _wait_for_claim(database_url: str, run_id: int, timeout_s: float = 120) -> float | None:
    """Seconds until the trainer claimed its run (None: not within the timeout)."""
    from sqlalchemy import select

    from app.db import make_engine
    from app.models import Run

    engine = make_engine(database_url)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < timeout_s:
            with engine.connect() as connection:
                if connection.scalar(select(Run.status).where(Run.id == run_id)) == "running":
                    return time.monotonic() - t0
            time.sleep(0.5)
        return None
    finally:
        engine.dispose()


def _tree_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process and its live descendants (/proc)."""
    parents: dict[int, int] = {}
    times: dict[int, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(entry)] = int(fields[1])
        times[int(entry)] = (int(fields[11]) + int(fields[12])) / tick
    tree, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        for child, ppid in parents.items():
            if ppid == parent and child not in tree:
                tree.add(child)
                frontier.append(child)
    return sum(times.get(p, 0.0) for p in tree)


def _stop(process: subprocess.Popen[bytes]) -> None:
    process.terminate()
    try:
        process.wait(30)
    except subprocess.TimeoutExpired:  # e.g. a server with hung requests never finishes them
        process.kill()
        process.wait(30)


def _postmaster_pid(server: object) -> int | None:
    """The throwaway PostgreSQL server's main process (its backends are its children)."""
    if server is None:
        return None
    try:
        return int((server.data / "postmaster.pid").read_text().split()[0])  # type: ignore[attr-defined]
    except (OSError, ValueError, IndexError):
        return None


def run_load(args: argparse.Namespace) -> Result:
    with tempfile.TemporaryDirectory(prefix="rbrl-load-") as tmp:
        server = None
        if args.database == "sqlite":
            database_url = f"sqlite:///{tmp}/load.db"
        else:
            from research.postgres import PostgresServer

            server = PostgresServer(port=free_port())
            server.start()
            database_url = server.create_database()
        try:
            tokens, _, trained_run, clip_s = setup(database_url, args.participants, args.queries)
            watch_s = 0.0 if args.no_watch else (clip_s if args.watch_seconds is None else args.watch_seconds)
            env = {**os.environ, "DATABASE_URL": database_url, "DATA_DIR": f"{tmp}/data",
                   "RESEARCHER_PASSWORD": "load-benchmark", "MUJOCO_GL": "egl"}
            port = free_port()
            web = subprocess.Popen(
                [sys.executable, "-m", "uvicorn", "--factory", "app.main:create_app", "--port", str(port),
                 "--workers", str(args.workers), "--log-level", "warning"], cwd=ROOT, env=env)
            trainer = None if args.no_trainer else subprocess.Popen(
                [sys.executable, "-m", "trainer", "--poll", "0.5"], cwd=ROOT, env=env,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                wait_for_web_app(port, path=STATIC)
                if trainer is not None:
                    if _wait_for_claim(database_url, trained_run) is None:
                        print("warning: the trainer did not claim its run within 120 s", file=sys.stderr)
                    time.sleep(5)  # past its start-up, into training
                postgres = _postmaster_pid(server)
                cpu0 = {"web": _tree_cpu_s(web.pid), "trainer": _tree_cpu_s(trainer.pid) if trainer else 0.0,
                        "clients": time.process_time(), "postgresql": _tree_cpu_s(postgres) if postgres else 0.0}
                load_start = os.getloadavg()
                started = dt.datetime.now(dt.UTC)
                tally = drive(f"http://127.0.0.1:{port}", tokens, args.seconds, watch_s)
                load_end = os.getloadavg()
                cpu = {"web": _tree_cpu_s(web.pid) - cpu0["web"],
                       "trainer": (_tree_cpu_s(trainer.pid) - cpu0["trainer"]) if trainer else 0.0,
                       "clients": time.process_time() - cpu0["clients"],
                       "postgresql": (_tree_cpu_s(postgres) - cpu0["postgresql"]) if postgres else 0.0}
            finally:
                for process in (web, trainer):
                    if process is not None:
                        _stop(process)
            matched, total, steps = stored_labels(database_url, tally.acknowledged, trained_run)
        finally:
            if server is not None:
                server.stop()

    lat, base = tally.latencies_ms, tally.baseline_ms or [float("nan")]
    if not lat:
        raise RuntimeError(f"no labels were given: {tally.errors[:3]}")
    return Result(
        started_utc=started.strftime("%Y-%m-%d %H:%M UTC"), database=args.database, workers=args.workers,
        participants=args.participants, seconds=args.seconds, watch_s=watch_s, trainer=not args.no_trainer,
        load_start=load_start, load_end=load_end, labels=len(lat), labels_per_s=len(lat) / args.seconds,
        p50_ms=percentile(lat, 50), p95_ms=percentile(lat, 95), p99_ms=percentile(lat, 99), max_ms=max(lat),
        baseline_p50_ms=percentile(base, 50), baseline_p95_ms=percentile(base, 95),
        baseline_p99_ms=percentile(base, 99), errors=len(tally.errors),
        first_error=tally.errors[0] if tally.errors else None, acknowledged=len(tally.acknowledged),
        stored_with_those_ids=matched, rows_total=total, empty_responses=tally.empty,
        # Each label costs a POST, a GET next and a static GET; this is all of the server's CPU.
        web_cpu_ms_per_label=1000 * cpu["web"] / len(lat), cpu_s=cpu, trainer_env_steps=steps,
    )


def _loadavg(values: tuple[float, float, float]) -> str:
    return ", ".join(f"{v:.2f}" for v in values)


def report(r: Result) -> str:
    pacing = f"each waits {r.watch_s:g} s (the clip) before answering" if r.watch_s else "no watching (back to back)"
    lines = [
        f"load: {r.participants} participants for {r.seconds:g} s, {pacing}; {r.database}, "
        f"{r.workers} web worker(s), trainer {'running' if r.trainer else 'off'}; {r.started_utc}",
        f"  load average at start {_loadavg(r.load_start)}, at end {_loadavg(r.load_end)}",
        f"  submit-then-next: p50 {r.p50_ms:.1f} ms, p95 {r.p95_ms:.1f} ms, p99 {r.p99_ms:.1f} ms, "
        f"max {r.max_ms:.0f} ms over {r.labels} labels ({r.labels_per_s:.1f} labels/s)",
        f"  baseline (static file, same server, same load): p50 {r.baseline_p50_ms:.1f} ms, "
        f"p95 {r.baseline_p95_ms:.1f} ms, p99 {r.baseline_p99_ms:.1f} ms; "
        f"p95 ratio {r.p95_ms / r.baseline_p95_ms:.1f}x",
        f"  errors: {r.errors}{' (first: ' + r.first_error + ')' if r.first_error else ''}; "
        f"no query ready (204): {r.empty_responses}",
        f"  labels acknowledged {r.acknowledged}, stored with those ids {r.stored_with_those_ids}, "
        f"rows in total {r.rows_total}: {'none lost, none twice' if r.intact else 'MISMATCH'}",
        f"  CPU during the run: web {r.cpu_s['web']:.1f} s ({r.web_cpu_ms_per_label:.1f} ms per label), "
        f"trainer {r.cpu_s['trainer']:.1f} s (env steps at the end: {r.trainer_env_steps}), "
        f"clients {r.cpu_s['clients']:.1f} s"
        + (f", PostgreSQL {r.cpu_s['postgresql']:.1f} s" if r.database == "postgresql" else ""),
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.load", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--participants", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--database", choices=["sqlite", "postgresql"], default="sqlite")
    parser.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    watch = parser.add_mutually_exclusive_group()
    watch.add_argument("--watch-seconds", type=float, default=None,
                       help="how long a clip plays before its answer (default: the clip's frames / fps, 1.5 s)")
    watch.add_argument("--no-watch", action="store_true", help="answer at once: back to back, a saturation figure")
    parser.add_argument("--queries", type=int, default=2000, help="queries queued per participant")
    parser.add_argument("--no-trainer", action="store_true", help="leave out the trainer worker")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--quick", action="store_true", help="5 participants for 5 seconds, 100 queries each")
    args = parser.parse_args(argv)
    if args.quick:
        args.participants, args.seconds, args.queries = 5, 5.0, 100
    if args.workers < 1 or args.participants < 1:
        parser.error("--workers and --participants must be at least 1")
    result = run_load(args)
    print(report(result))
    if args.json:
        args.json.write_text(json.dumps({**asdict(result), "intact": result.intact}, indent=2) + "\n")
    return 0 if not result.errors and result.intact else 1


if __name__ == "__main__":
    raise SystemExit(main())
