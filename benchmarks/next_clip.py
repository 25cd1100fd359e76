"""Time to next clip: from a key press (the label) to the next clip playing, in headless Chromium.

    python -m benchmarks.next_clip [--labels 40]

A real server on loopback with a full queue; Debian's Chromium opens the participant page,
waits until the upcoming clip is preloaded, presses a rating key and measures in the page
(performance.now) until the new clip is on screen and playing. Baseline, in the same run:
one fetch() round trip from the page to the server (GET the stage), which is what any design
without preloading waits for at least, before it even loads a clip.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import threading
import time

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", "--disable-quic", "--autoplay-policy=no-user-gesture-required"]

# Press `key` and resolve with ms until a different query's clip is on screen and playing.
MEASURE_JS = """async (key) => {
  const stage = document.querySelector('#stage');
  const before = stage.dataset.queryId;
  const playing = () => {
    const videos = [...stage.querySelectorAll('video.is-active')];
    return stage.dataset.queryId !== before && videos.length > 0
      && videos.every((v) => v.dataset.queryId === stage.dataset.queryId && v.readyState >= 3 && !v.paused);
  };
  const t0 = performance.now();
  document.dispatchEvent(new KeyboardEvent('keydown', {key, bubbles: true}));
  while (!playing()) await new Promise((r) => requestAnimationFrame(r));
  return performance.now() - t0;
}"""

UPCOMING_READY_JS = """() => {
  const stage = document.querySelector('#stage');
  const id = stage.dataset.upcomingId;
  const videos = [...stage.querySelectorAll('video.clip')]
    .filter((v) => id && v.dataset.queryId === id && !v.classList.contains('is-active'));
  return videos.length > 0 && videos.every((v) => v.readyState >= 3);
}"""

ROUND_TRIP_JS = """async (url) => { const t0 = performance.now(); await fetch(url); return performance.now() - t0; }"""


def _study(session_factory, segment, clip, *, n_queries: int) -> str:  # type: ignore[no-untyped-def]
    """An open-flow rating experiment with one participant and `n_queries` queued queries, each
    with a clip of its own (so no clip is in the browser's cache before it is preloaded)."""
    from app.conditions import RatingCondition, dump_conditions
    from app.experiments.records import assign, create_participant, create_run
    from app.models import Experiment, utcnow
    from trainer import store

    condition = RatingCondition(n_classes=4)
    with session_factory() as session:
        experiment = Experiment(name="next clip", env_id="HalfCheetah-v5", env_kwargs={},
                                conditions=dump_conditions([condition]), flow="open", total_steps=10_000)
        session.add(experiment)
        session.flush()
        run = create_run(session, experiment=experiment, condition=condition)
        participant = create_participant(session, experiment=experiment)
        assign(session, participant=participant, run=run, position=0, started_at=utcnow())
        for _ in range(n_queries):
            segment_row = store.save_segment(session, run_id=run.id, segment=segment)
            clip_row = store.save_clip(session, segment_id=segment_row.id, clip=clip)
            store.enqueue_query(session, run_id=run.id, kind="rating", clip_a_id=clip_row.id, score=0.0)
        session.commit()
        return participant.token


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.next_clip", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--labels", type=int, default=40)
    parser.add_argument("--quick", action="store_true", help="5 labels")
    args = parser.parse_args(argv)
    if args.quick:
        args.labels = 5
    os.environ.setdefault("MUJOCO_GL", "egl")
    import uvicorn
    from playwright.sync_api import sync_playwright

    from app.db import make_engine, make_session_factory
    from app.main import create_app
    from app.migrate import upgrade
    from app.settings import Settings
    from research.harness import free_port, record_segment
    from run_settings.sections import RenderConfig
    from trainer.rl.render import SegmentRenderer

    with tempfile.TemporaryDirectory(prefix="rbrl-next-") as tmp:
        url = f"sqlite:///{tmp}/next.db"
        upgrade(url)
        segment = record_segment()
        with SegmentRenderer("HalfCheetah-v5", {}, RenderConfig()) as renderer:
            clip = renderer.render_clip(segment.qpos, segment.qvel)
        engine = make_engine(url)
        token = _study(make_session_factory(engine), segment, clip, n_queries=args.labels + 5)
        port = free_port()
        app = create_app(Settings(database_url=url, data_dir=f"{tmp}/data", researcher_password="bench", port=port))
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        while not server.started:
            time.sleep(0.05)
        swaps, trips = [], []
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
                page = browser.new_page()
                page.goto(f"http://127.0.0.1:{port}/p/{token}")
                for i in range(args.labels):
                    page.wait_for_function(UPCOMING_READY_JS, timeout=30_000)
                    trips.append(page.evaluate(ROUND_TRIP_JS, f"/api/participant/{token}/stage"))
                    swaps.append(page.evaluate(MEASURE_JS, str(1 + i % 4)))
                browser.close()
        finally:
            server.should_exit = True
            thread.join(10)
            app.state.engine.dispose()
            engine.dispose()

    def p95(values: list[float]) -> float:
        return sorted(values)[min(len(values) - 1, round(0.95 * (len(values) - 1)))]

    print(f"time to next clip, {args.labels} labels, headless Chromium on loopback, queue full")
    print(f"  key press -> next clip playing: median {statistics.median(swaps):.1f} ms, p95 {p95(swaps):.1f} ms "
          f"(target p95 < 100 ms)")
    print(f"  baseline, one fetch round trip to the server: median {statistics.median(trips):.1f} ms, "
          f"p95 {p95(trips):.1f} ms")
    print(f"  ratio of medians: {statistics.median(swaps) / statistics.median(trips):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
