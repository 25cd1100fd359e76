"""The research harness: synthetic teachers and their noise models, teacher ranges, and the
wiring that lets a teacher answer the worker's own queries. The worker never imports it."""

import trainer  # noqa: F401  (sets MUJOCO_GL before anything loads mujoco)
