"""Trainer throughput: a full learned-reward run vs plain stable-baselines3 PPO on the true reward.

    python -m benchmarks.trainer [--steps 30000] [--repeats 2] [--pace 14]

Both sides: HalfCheetah-v5, the same PPO hyperparameters (trainer.config.PPOConfig), one env,
one torch thread, on this machine, interleaved (plain, learned, plain, learned, ...). The
learned-reward run is the real worker (`trainer.worker.train_run`) with everything as
configured by default: reward model in the loop, segment recording, query selection by
disagreement, retraining every 10 labels, and clips rendered and encoded in the run's clip
process, while a scripted rater labels through the real web app (its own process) at
`--pace` labels per minute (the paper's people gave 14 ratings a minute).

Throughput on both sides is env steps between the first and the last rollout end divided by
the time between them, so set-up (imports, spawning, the first clips) counts on neither side.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _plain_ppo(steps: int, seed: int) -> float:
    """Env steps/s of SB3 PPO on the true reward, rollout end to rollout end."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from trainer.config import PPOConfig
    from trainer.envs import make_vec_env
    from trainer.ppo import make_ppo

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.marks: list[tuple[int, float]] = []

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            self.marks.append((self.model.num_timesteps, time.perf_counter()))

    ppo = PPOConfig()
    torch.set_num_threads(ppo.torch_threads)
    venv = make_vec_env("HalfCheetah-v5", {}, seed=seed)
    model = make_ppo(venv, ppo, seed=seed)
    clock = Clock()
    model.learn(total_timesteps=steps, callback=clock)
    venv.close()
    return _rate(clock.marks)


def _rate(marks: list[tuple[int, float]]) -> float:
    (s0, t0), (s1, t1) = marks[0], marks[-1]
    if s1 == s0:
        raise ValueError("need at least two rollouts: raise --steps")
    return (s1 - s0) / (t1 - t0)


def _rater(base_url: str, token: str, pace: float, stop: threading.Event) -> None:
    """A scripted participant: random ratings at `pace` labels a minute (0: as fast as it can)."""
    import httpx

    rng = np.random.default_rng(0)
    interval = 60.0 / pace if pace > 0 else 0.0
    with httpx.Client(base_url=base_url, timeout=10) as http:
        while not stop.is_set():
            started = time.monotonic()
            r = http.get(f"/api/participant/{token}/next")
            if r.status_code != 200:
                stop.wait(0.5)
                continue
            query = r.json()
            http.post(
                f"/api/participant/{token}/labels",
                json={"id": os.urandom(16).hex(), "query_id": query["query_id"],
                      "rating": int(rng.integers(len(query["classes"])))},
            )
            stop.wait(max(0.0, interval - (time.monotonic() - started)))


def _learned(steps: int, seed: int, pace: float) -> tuple[float, int, int]:
    """Env steps/s of the real worker on a learned reward; also labels given and clips made."""
    from sqlalchemy import func, select

    from app.conditions import RatingCondition, dump_conditions
    from app.db import make_engine, make_session_factory
    from app.migrate import upgrade
    from app.models import Clip, Experiment, Label, Metric, utcnow
    from app.services.experiments import assign, create_participant, create_run
    from tests.conftest import free_port
    from trainer import store
    from trainer.worker import default_worker_id, train_run

    with tempfile.TemporaryDirectory(prefix="rbrl-bench-") as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        upgrade(url)
        engine = make_engine(url)
        factory = make_session_factory(engine)
        with factory() as session:
            condition = RatingCondition(n_classes=4)
            experiment = Experiment(name="bench", env_id="HalfCheetah-v5", flow="open",
                                    conditions=dump_conditions([condition]), total_steps=steps)
            session.add(experiment)
            session.flush()
            run = create_run(session, experiment=experiment, condition=condition, seed=seed)
            participant = create_participant(session, experiment=experiment)
            assign(session, participant=participant, run=run, position=0, started_at=utcnow())
            session.commit()
            run_id, token = run.id, participant.token
        port = free_port()
        web = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--factory", "app.main:create_app", "--port", str(port),
             "--log-level", "warning"],
            cwd=ROOT, env={**os.environ, "DATABASE_URL": url, "RESEARCHER_PASSWORD": "bench-only"},
        )
        stop = threading.Event()
        rater = threading.Thread(target=_rater, args=(f"http://127.0.0.1:{port}", token, pace, stop), daemon=True)
        try:
            _wait_for(port)
            rater.start()
            with factory() as session:
                store.claim_run(session, worker_id=default_worker_id(), lease_s=600)
            train_run(session_factory=factory, run_id=run_id, worker_id=default_worker_id(),
                      data_dir=Path(tmp) / "data", stop=threading.Event())
        finally:
            stop.set()
            web.terminate()
            web.wait(10)
        with factory() as session:
            rows = session.execute(
                select(Metric.value, Metric.created_at)
                .where(Metric.run_id == run_id, Metric.name == "env_steps")
                .order_by(Metric.id)
            ).all()
            labels = session.scalar(select(func.count(Label.id)))
            clips = session.scalar(select(func.count(Clip.id)))
        engine.dispose()
    return _rate([(int(v), t.timestamp()) for v, t in rows]), int(labels or 0), int(clips or 0)


def _wait_for(port: int) -> None:
    import httpx

    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            httpx.get(f"http://127.0.0.1:{port}/static/style.css", timeout=1)
            return
        except httpx.HTTPError:
            time.sleep(0.2)
    raise RuntimeError("the web app did not start")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.trainer", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30_000, help="env steps per run (default 30000)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--pace", type=float, default=14.0, help="rater labels per minute; 0 = flat out")
    parser.add_argument("--quick", action="store_true", help="a smoke-test size: 6144 steps, 1 repeat")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.repeats = 6144, 1
    os.environ.setdefault("MUJOCO_GL", "egl")
    import trainer  # noqa: F401
    from trainer.envs import route_mujoco_warnings

    route_mujoco_warnings()
    plain, learned = [], []
    labels = clips = 0
    for i in range(args.repeats):
        plain.append(_plain_ppo(args.steps, seed=i))
        rate, labels, clips = _learned(args.steps, seed=i, pace=args.pace)
        learned.append(rate)
        print(f"repeat {i + 1}: plain PPO {plain[-1]:.0f} steps/s, learned reward {rate:.0f} steps/s "
              f"({labels} labels, {clips} clips)", flush=True)
    p, q = statistics.median(plain), statistics.median(learned)
    print(f"\ntrainer throughput, HalfCheetah-v5, {args.steps} steps x {args.repeats}, rater {args.pace:g}/min")
    print(f"  baseline (SB3 PPO, true reward): {p:.0f} env steps/s")
    print(f"  learned-reward run (full loop):  {q:.0f} env steps/s")
    print(f"  ratio: {q / p:.2f} (target >= 0.9)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
