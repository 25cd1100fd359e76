"""Trainer throughput: a full learned-reward run vs plain stable-baselines3 PPO on the true reward.

    python -m benchmarks.trainer [--steps 61440] [--repeats 3] [--pace 14] [--n-envs N]
    python -m benchmarks.trainer --updates 10    # one PPO update: SB3 as it is, each lever, the worker's

All sides: HalfCheetah-v5, the same PPO hyperparameters (the env's zoo preset in
`run_settings.sections.PPO_PRESETS`, the worker's default), one torch thread, on this machine,
interleaved (plain 1 env, plain N envs, learned N envs; the next repeat in reverse, as the
machine's speed drifts). The baselines are
plain SB3 PPO on SB3's own env stack, its own Adam and its own update: one env (the zoo's setting, and the
target's yardstick: the learned run at >= 1.6x it), and the learned run's number of envs
(>= 1.0x). The learned-reward run is the real worker (`trainer.worker.train_run`) with
everything as configured by default (N envs, `--n-envs` to change it): reward model in the
loop, segment recording, query selection by disagreement, retraining every 10 labels, and
clips rendered and encoded in the run's clip process, while a scripted rater labels through
the real web app (its own process) at `--pace` labels per minute (the paper's people gave 14
ratings a minute). The default size is long enough for that rater's labels to retrain the
reward model during the measured window; the count is printed.

Throughput on every side is env steps between the first and the last rollout end divided by
the time between them, so set-up (imports, spawning, the first clips) counts on none.
Beside wall time, the learner thread's own CPU time per step is measured (`time.thread_time`):
what the learner does itself, which busy neighbours on a shared machine inflate far less than
wall time. Its ratio misses what wall time sees of other threads and processes (the retraining
thread's share of the GIL, the clip process's share of the cores).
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
from dataclasses import dataclass
from pathlib import Path
from typing import Self

import numpy as np

from benchmarks.common import QUICK_RENDER, wait_for_web_app

ROOT = Path(__file__).resolve().parent.parent


Mark = tuple[int, float, float]  # (env steps, wall s, learner-thread CPU s) at a rollout end


@dataclass(frozen=True)
class Rate:
    steps_per_s: float
    cpu_us_per_step: float


def _mark(steps: int) -> Mark:
    return steps, time.perf_counter(), time.thread_time()


def _plain_ppo(steps: int, seed: int, n_envs: int) -> Rate:
    """SB3 PPO on the true reward with `n_envs` envs, rollout end to rollout end."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    from run_settings.sections import ppo_config
    from trainer.rl.ppo import make_ppo, normalize_for_ppo, use_torch_settings

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.marks: list[Mark] = []

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            self.marks.append(_mark(self.model.num_timesteps))

    # The worker's hyperparameters for the env (its zoo preset) with SB3's own Adam and torch's
    # own distribution checks (a learned run earlier in this process turned them off).
    ppo = ppo_config("HalfCheetah-v5", {"n_envs": n_envs, **PLAIN_SB3})
    use_torch_settings(ppo)
    # SB3's own env stack (gym.make + Monitor in a DummyVecEnv, VecNormalize as the preset
    # says), nothing of the trainer's.
    venv = normalize_for_ppo(make_vec_env("HalfCheetah-v5", n_envs=ppo.n_envs, seed=seed), ppo, learned_reward=False)
    model = make_ppo(venv, ppo, seed=seed)
    clock = Clock()
    model.learn(total_timesteps=steps, callback=clock)
    venv.close()
    return _rate(clock.marks)


PLAIN_SB3 = {"fused_adam": False, "distribution_checks": True, "compile_loss": False}
"""The PPOConfig fields on which plain SB3 PPO differs from the worker's: its own Adam, torch's
default distribution checks and its own PPO.train."""

UPDATE_SIDES = {
    "SB3 as it is": PLAIN_SB3,
    "fused Adam": {**PLAIN_SB3, "fused_adam": True},
    "fused Adam, no distribution checks": {**PLAIN_SB3, "fused_adam": True, "distribution_checks": False},
    "the worker's (those and the compiled loss)": {},  # PPOConfig's own defaults
}


def _update_times(updates: int, n_envs: int) -> dict[str, list[float]]:
    """Seconds per PPO update (SB3's `train()` on one collected rollout) on each side of
    `UPDATE_SIDES`, interleaved, the worker's preset otherwise."""
    from stable_baselines3.common.env_util import make_vec_env

    from run_settings.sections import ppo_config
    from trainer.rl.ppo import make_ppo, normalize_for_ppo, use_torch_settings

    sides = {}
    for name, fields in UPDATE_SIDES.items():
        ppo = ppo_config("HalfCheetah-v5", {"n_envs": n_envs, **fields})
        use_torch_settings(ppo)
        venv = normalize_for_ppo(make_vec_env("HalfCheetah-v5", n_envs=n_envs, seed=0), ppo, learned_reward=False)
        model = make_ppo(venv, ppo, seed=0)
        model.learn(total_timesteps=ppo.n_steps)  # one rollout and its update (warm-up)
        sides[name] = (ppo, model)
    times: dict[str, list[float]] = {name: [] for name in sides}
    for _ in range(updates):
        for name, (ppo, model) in sides.items():
            use_torch_settings(ppo)
            started = time.perf_counter()
            model.train()
            times[name].append(time.perf_counter() - started)
    return times


def _rate(marks: list[Mark]) -> Rate:
    (s0, t0, c0), (s1, t1, c1) = marks[0], marks[-1]
    if s1 == s0:
        raise ValueError("need at least two rollouts: raise --steps")
    return Rate((s1 - s0) / (t1 - t0), 1e6 * (c1 - c0) / (s1 - s0))


def _rater(base_url: str, token: str, pace: float, stop: threading.Event, empty: list[float]) -> None:
    """A scripted participant: random ratings at `pace` labels a minute (0: as fast as it can);
    `empty` gets the time (s from its start) of each ask that found no clip ready."""
    from research.participant_client import ParticipantApiError, ParticipantClient, RequestStopped

    rng = np.random.default_rng(0)
    interval = 60.0 / pace if pace > 0 else 0.0
    start = time.monotonic()
    with ParticipantClient(f"{base_url}/p/{token}", timeout_s=10, stop=stop) as participant:
        while not stop.is_set():
            started = time.monotonic()
            try:
                query = participant.next()
                if query is not None:
                    participant.label(query, int(rng.integers(len(query.classes))))
            except RequestStopped:
                return
            except ParticipantApiError:  # e.g. the run finished under it: ask again later
                query = None
            if query is None:
                empty.append(time.monotonic() - start)
                stop.wait(0.5)
                continue
            stop.wait(max(0.0, interval - (time.monotonic() - started)))


@dataclass(frozen=True)
class LearnedRun:
    rate: Rate
    labels: int
    clips: int
    rounds: int
    """Retraining rounds swapped in between the first and the last rollout end."""
    waits: int
    """Times the rater asked for a clip and none was ready, after its first minute."""


SIDES = ("plain 1 env", "plain N envs", "learned")
"""The sides of a repeat, in the order of the even repeats (the odd ones run them in reverse)."""

WITHOUT = ("labels", "retraining", "clips", "compiled-loss")
"""Parts `--without` can leave out of the learned run, to see what each costs or gives."""


class _NoClipProcess:
    """In place of the run's clip process (`--without clips`): takes jobs and makes nothing."""

    in_flight = 0

    def __init__(self, **_: object) -> None:
        self.errors: list[str] = []

    def submit(self, job: object) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        pass


def _learned(steps: int, seed: int, pace: float, n_envs: int, without: frozenset[str] = frozenset(),
             render: dict[str, int] | None = None) -> LearnedRun:
    """The real worker on a learned reward, with what it did; `without` leaves parts out, `render`
    overrides the clips' settings."""
    from contextlib import ExitStack
    from unittest import mock

    from sqlalchemy import func, select

    from app.conditions import RatingCondition, dump_conditions
    from app.db import make_engine, make_session_factory
    from app.experiments.records import assign, create_participant, create_run
    from app.migrate import upgrade
    from app.models import Clip, Experiment, Label, Metric, utcnow
    from research.harness import free_port
    from trainer import retraining, store, worker
    from trainer.worker import FeedbackLoop, default_worker_id, train_run

    # The worker runs in this thread; mark each rollout end as it reaches the feedback loop.
    marks: list[Mark] = []
    original = FeedbackLoop.between_rollouts  # unpatched: the patch below is undone on exit

    def marked(self: FeedbackLoop, model) -> None:  # type: ignore[no-untyped-def]
        marks.append(_mark(int(model.num_timesteps)))
        original(self, model)

    with tempfile.TemporaryDirectory(prefix="rbrl-bench-") as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        upgrade(url)
        engine = make_engine(url)
        factory = make_session_factory(engine)
        with factory() as session:
            condition = RatingCondition(n_classes=4)
            experiment = Experiment(name="bench", env_id="HalfCheetah-v5", flow="open",
                                    conditions=dump_conditions([condition]), total_steps=steps,
                                    trainer_config={"ppo": {"n_envs": n_envs,
                                                            "compile_loss": "compiled-loss" not in without},
                                                    **({"render": render} if render else {})})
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
        empty: list[float] = []
        rater = threading.Thread(
            target=_rater, args=(f"http://127.0.0.1:{port}", token, pace, stop, empty), daemon=True
        )
        try:
            wait_for_web_app(port)
            if "labels" not in without:
                rater.start()
            with factory() as session:
                store.claim_run(session, worker_id=default_worker_id(), lease_s=600)
            with ExitStack() as parts:
                parts.enter_context(mock.patch.object(FeedbackLoop, "between_rollouts", marked))
                if "retraining" in without:
                    parts.enter_context(mock.patch.object(retraining.Retrainer, "due", lambda *_: False))
                if "clips" in without:  # nothing to label either
                    parts.enter_context(mock.patch.object(worker, "ClipWriter", _NoClipProcess))
                train_run(session_factory=factory, run_id=run_id, worker_id=default_worker_id(),
                          data_dir=Path(tmp) / "data", stop=threading.Event())
        finally:
            stop.set()
            web.terminate()
            web.wait(10)
        with factory() as session:
            labels = session.scalar(select(func.count(Label.id)))
            clips = session.scalar(select(func.count(Clip.id)))
            rounds = session.scalar(
                select(func.count(Metric.id)).where(
                    Metric.name == "reward_train_seconds", Metric.step > marks[0][0], Metric.step <= marks[-1][0]
                )
            )
        engine.dispose()
    waits = sum(1 for t in empty if t > 60.0)
    return LearnedRun(_rate(marks), int(labels or 0), int(clips or 0), int(rounds or 0), waits)


def main(argv: list[str] | None = None) -> int:
    from run_settings.sections import ppo_config

    parser = argparse.ArgumentParser(prog="python -m benchmarks.trainer", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=61_440, help="env steps per run (default 61440)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--pace", type=float, default=14.0, help="rater labels per minute; 0 = flat out")
    parser.add_argument("--n-envs", type=int, default=ppo_config("HalfCheetah-v5").n_envs,
                        help="envs of the learned run and of the second baseline (default: the worker's)")
    parser.add_argument("--updates", type=int, metavar="N",
                        help="instead: time N PPO updates of SB3 as it is, with fused Adam, also without "
                             "distribution checks, and as the worker runs them (those and the compiled loss), "
                             "interleaved")
    parser.add_argument("--quick", action="store_true", help="a smoke-test size: 6144 steps, 1 repeat, 64 x 48 clips")
    parser.add_argument("--without", choices=WITHOUT, action="append", default=[],
                        help="leave a part out of the learned run, to see what it costs (repeatable): labels (no "
                             "rater), retraining (labels never retrain the model), clips (no clip process, so "
                             "no queries and no labels), compiled-loss (SB3's own PPO.train)")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.repeats = 6144, 1
    os.environ.setdefault("MUJOCO_GL", "egl")
    import trainer  # noqa: F401
    from trainer.rl.envs import route_mujoco_warnings

    route_mujoco_warnings()
    n = args.n_envs
    if args.updates:
        times = _update_times(args.updates, n)
        medians = {name: statistics.median(t) for name, t in times.items()}
        base = medians["SB3 as it is"]
        print(f"PPO update (HalfCheetah-v5 preset, {n} envs, {args.updates} each, interleaved; medians, "
              "ratio to SB3 as it is): " + "; ".join(f"{name} {1e3 * m:.0f} ms ({m / base:.2f})" for name, m in medians.items()))
        return 0
    one: list[Rate] = []
    same: list[Rate] = []
    learned: list[Rate] = []
    waits: list[int] = []
    load_start = os.getloadavg()
    for i in range(args.repeats):
        # Every other repeat runs the sides in reverse (ABC, CBA, ABC, ...): this machine's speed
        # drifts within minutes, and a fixed order would hand the drift to one side.
        rates: dict[str, Rate] = {}
        run: LearnedRun | None = None
        for side in SIDES if i % 2 == 0 else SIDES[::-1]:
            if side == "learned":
                run = _learned(args.steps, seed=i, pace=args.pace, n_envs=n, without=frozenset(args.without),
                               render=QUICK_RENDER if args.quick else None)
            elif side == "plain 1 env":
                rates[side] = _plain_ppo(args.steps, seed=i, n_envs=1)
            elif n > 1:  # with one env, the plain 1-env run is this side too
                rates[side] = _plain_ppo(args.steps, seed=i, n_envs=n)
        assert run is not None
        one.append(rates["plain 1 env"])
        same.append(rates.get("plain N envs", one[-1]))
        learned.append(run.rate)
        waits.append(run.waits)
        print(f"repeat {i + 1}: plain PPO 1 env {one[-1].steps_per_s:.0f} steps/s, {n} envs "
              f"{same[-1].steps_per_s:.0f}; learned reward {n} envs {run.rate.steps_per_s:.0f} "
              f"({run.rate.cpu_us_per_step:.0f} µs learner CPU/step, plain {n} envs "
              f"{same[-1].cpu_us_per_step:.0f}); ratios {run.rate.steps_per_s / one[-1].steps_per_s:.2f} and "
              f"{run.rate.steps_per_s / same[-1].steps_per_s:.2f} ({run.labels} labels, {run.clips} clips, "
              f"{run.rounds} retraining rounds swapped in; the rater found no clip ready {run.waits} times after "
              "its first minute)", flush=True)
    load_end = os.getloadavg()

    def median(rates: list[Rate]) -> float:
        return statistics.median(r.steps_per_s for r in rates)

    def ratio(base: list[Rate]) -> float:
        return statistics.median(b.steps_per_s / a.steps_per_s for a, b in zip(base, learned))

    what = f"without {', '.join(sorted(args.without))}" if args.without else "full loop"
    cpu_same = statistics.median(r.cpu_us_per_step for r in same)
    cpu_learned = statistics.median(r.cpu_us_per_step for r in learned)
    print(f"\ntrainer throughput, HalfCheetah-v5, {args.steps} steps x {args.repeats}, rater {args.pace:g}/min")
    print(f"  load average (1, 5, 15 min): start {load_start[0]:.2f} {load_start[1]:.2f} {load_start[2]:.2f}, "
          f"end {load_end[0]:.2f} {load_end[1]:.2f} {load_end[2]:.2f}")
    print(f"  baseline (SB3 PPO, true reward, 1 env):   {median(one):.0f} env steps/s")
    print(f"  baseline (SB3 PPO, true reward, {n} envs): {median(same):.0f} env steps/s, "
          f"learner thread {cpu_same:.0f} µs CPU per step")
    print(f"  learned-reward run, {n} envs ({what}): {median(learned):.0f} env steps/s, "
          f"learner thread {cpu_learned:.0f} µs CPU per step")
    print(f"  ratio to 1 env (wall, median of the per-repeat ratios): {ratio(one):.2f} (target >= 1.6)")
    print(f"  ratio to {n} envs (wall, median of the per-repeat ratios): {ratio(same):.2f} (target >= 1.0)")
    print(f"  ratio to {n} envs (learner-thread CPU per step, baseline / learned): {cpu_same / cpu_learned:.2f}")
    print(f"  asks that found no clip ready after the rater's first minute: {', '.join(map(str, waits))} "
          "(per repeat; target 0)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
