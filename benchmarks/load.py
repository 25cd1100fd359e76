"""Load: N scripted participants labelling as fast as the clips allow, against a live server.

    python -m benchmarks.load [--participants 20] [--seconds 30] [--database sqlite|postgresql]

The web app runs as its own uvicorn process on loopback, with a trainer worker training a run
beside it. Queries are queued before the start (one real rendered clip, reused), so the figure
is the web app's, not the renderer's. Each participant loops: POST a label for the query on
screen, then GET next (submit-then-next, what a person waits for), timed on the client.
Baseline, in the same run under the same load: GET of a static file from the same server.

At the end every acknowledged label id is looked up in the database: labels stored vs
acknowledged must match exactly (none lost, none twice).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass
class Tally:
    latencies_ms: list[float] = field(default_factory=list)
    baseline_ms: list[float] = field(default_factory=list)
    acknowledged: set[str] = field(default_factory=set)
    errors: list[str] = field(default_factory=list)
    empty: int = 0


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100 * (len(ordered) - 1))))]


async def participant(http, token: str, deadline: float, tally: Tally) -> None:  # type: ignore[no-untyped-def]
    r = await http.get(f"/api/participant/{token}/next")
    while time.monotonic() < deadline:
        if r.status_code == 204:
            tally.empty += 1
            await asyncio.sleep(float(r.headers.get("retry-after", 1)))
            r = await http.get(f"/api/participant/{token}/next")
            continue
        if r.status_code != 200:
            tally.errors.append(f"next {r.status_code}: {r.text[:200]}")
            return
        query = r.json()
        label_id = uuid.uuid4().hex
        started = time.perf_counter()
        posted = await http.post(
            f"/api/participant/{token}/labels",
            json={"id": label_id, "query_id": query["query_id"], "rating": 1, "response_ms": 500.0},
        )
        r = await http.get(f"/api/participant/{token}/next")
        tally.latencies_ms.append((time.perf_counter() - started) * 1000)
        if posted.status_code in (200, 201):
            tally.acknowledged.add(label_id)
        else:
            tally.errors.append(f"label {posted.status_code}: {posted.text[:200]}")
        b0 = time.perf_counter()
        await http.get("/static/style.css")
        tally.baseline_ms.append((time.perf_counter() - b0) * 1000)


async def drive(base_url: str, tokens: list[str], seconds: float) -> Tally:
    import httpx

    tally = Tally()
    limits = httpx.Limits(max_connections=len(tokens) + 5)
    async with httpx.AsyncClient(base_url=base_url, timeout=30, limits=limits) as http:
        deadline = time.monotonic() + seconds
        await asyncio.gather(*(participant(http, t, deadline, tally) for t in tokens))
    return tally


def setup(database_url: str, n_participants: int, queries_per_participant: int) -> tuple[list[str], int]:
    """An open-flow experiment: one run to label, another for the trainer to train."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from app.conditions import RatingCondition, dump_conditions
    from app.db import make_engine, make_session_factory
    from app.migrate import upgrade
    from app.models import Experiment, utcnow
    from app.services.experiments import assign, create_participant, create_run
    from tests.conftest import add_rating_queries, record_segment
    from trainer.render import RenderConfig, SegmentRenderer

    upgrade(database_url)
    segment = record_segment()
    with SegmentRenderer("HalfCheetah-v5", {}, RenderConfig()) as renderer:
        clip = renderer.render_clip(segment.qpos, segment.qvel)
    engine = make_engine(database_url)
    with make_session_factory(engine)() as session:
        condition = RatingCondition(n_classes=4)
        experiment = Experiment(name="load", env_id="HalfCheetah-v5", flow="open",
                                conditions=dump_conditions([condition]), total_steps=10_000_000)
        session.add(experiment)
        session.flush()
        labelled = create_run(session, experiment=experiment, condition=condition)
        labelled.status = "done"  # its queries are pre-made; the trainer trains the other run
        trained = create_run(session, experiment=experiment, condition=condition)
        tokens = []
        for _ in range(n_participants):
            p = create_participant(session, experiment=experiment)
            assign(session, participant=p, run=labelled, position=0, started_at=utcnow())
            tokens.append(p.token)
        add_rating_queries(session, run_id=labelled.id, segment=segment, clip=clip,
                           n=n_participants * queries_per_participant)
        session.commit()
        labelled_id = labelled.id
        del trained
    engine.dispose()
    return tokens, labelled_id


def stored_labels(database_url: str, ids: set[str]) -> tuple[int, int]:
    """(rows whose client id was acknowledged, all label rows)."""
    from sqlalchemy import func, select

    from app.db import make_engine, make_session_factory
    from app.models import Label

    engine = make_engine(database_url)
    with make_session_factory(engine)() as session:
        client_ids = session.scalars(select(Label.client_id)).all()
        total = session.scalar(select(func.count(Label.id))) or 0
    engine.dispose()
    return sum(1 for c in client_ids if c in ids), int(total)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.load", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--participants", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--database", choices=["sqlite", "postgresql"], default="sqlite")
    parser.add_argument("--no-trainer", action="store_true", help="leave out the trainer worker")
    parser.add_argument("--quick", action="store_true", help="5 participants for 5 seconds")
    args = parser.parse_args(argv)
    if args.quick:
        args.participants, args.seconds = 5, 5.0
    from tests.conftest import free_port

    with tempfile.TemporaryDirectory(prefix="rbrl-load-") as tmp:
        server = None
        if args.database == "sqlite":
            database_url = f"sqlite:///{tmp}/load.db"
        else:
            from tests.postgres import PostgresServer

            server = PostgresServer(port=free_port())
            server.start()
            database_url = server.create_database()
        try:
            tokens, _ = setup(database_url, args.participants, queries_per_participant=2000)
            env = {**os.environ, "DATABASE_URL": database_url, "DATA_DIR": f"{tmp}/data",
                   "RESEARCHER_PASSWORD": "load-benchmark", "MUJOCO_GL": "egl"}
            port = free_port()
            web = subprocess.Popen(
                [sys.executable, "-m", "uvicorn", "--factory", "app.main:create_app", "--port", str(port),
                 "--log-level", "warning"], cwd=ROOT, env=env)
            trainer = None if args.no_trainer else subprocess.Popen(
                [sys.executable, "-m", "trainer", "--poll", "0.5"], cwd=ROOT, env=env,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                _wait_for(port)
                time.sleep(5 if trainer else 0)  # let the trainer get going
                tally = asyncio.run(drive(f"http://127.0.0.1:{port}", tokens, args.seconds))
            finally:
                for process in (web, trainer):
                    if process is not None:
                        process.terminate()
                        process.wait(30)
            matched, total = stored_labels(database_url, tally.acknowledged)
        finally:
            if server is not None:
                server.stop()

    lat = tally.latencies_ms
    if not lat:
        print("no labels were given:", tally.errors[:3])
        return 1
    base = statistics.median(tally.baseline_ms)
    print(f"load: {args.participants} participants for {args.seconds:g} s on {args.database}, "
          f"trainer {'off' if args.no_trainer else 'running'}")
    print(f"  submit-then-next latency: p50 {percentile(lat, 50):.1f} ms, p95 {percentile(lat, 95):.1f} ms, "
          f"p99 {percentile(lat, 99):.1f} ms over {len(lat)} labels ({len(lat) / args.seconds:.0f} labels/s)")
    print(f"  baseline (static file, same server, same load): p50 {base:.1f} ms, "
          f"p95 {percentile(tally.baseline_ms, 95):.1f} ms; p50 ratio {percentile(lat, 50) / base:.1f}x")
    print(f"  errors: {len(tally.errors)}{' (first: ' + tally.errors[0] + ')' if tally.errors else ''}")
    print(f"  labels acknowledged {len(tally.acknowledged)}, stored with those ids {matched}, "
          f"rows in total {total}: {'none lost, none twice' if matched == len(tally.acknowledged) == total else 'MISMATCH'}")
    return 0 if not tally.errors and matched == len(tally.acknowledged) == total else 1


def _wait_for(port: int) -> None:
    import httpx

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            httpx.get(f"http://127.0.0.1:{port}/static/style.css", timeout=1)
            return
        except httpx.HTTPError:
            time.sleep(0.2)
    raise RuntimeError("the web app did not start")


if __name__ == "__main__":
    raise SystemExit(main())
