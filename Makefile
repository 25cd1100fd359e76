# Two commands do everything on a fresh machine: `make run` and `make test`.

VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The CPU wheel of this version lies on disk here; an unpinned torch pulls a multi-GB CUDA build.
TORCH  ?= torch==2.13.0
WORKERS ?= 1
APT    := DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends

.PHONY: run test check system-deps test-deps clean bench bench-learning bench-load bench-study bench-dataset

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[test]"
	touch $(STAMP)

# Off-screen MuJoCo rendering needs Mesa's EGL (llvmpipe without a GPU, NVIDIA's driver with one);
# torch.compile's CPU backend builds PPO's compiled loss with a C++ compiler (trainer/rl/ppo_update.py).
SYSTEM_APT := libegl1 libgl1-mesa-dri g++
system-deps:
	@dpkg -s $(SYSTEM_APT) >/dev/null 2>&1 || { apt-get update -q && $(APT) $(SYSTEM_APT); }

# The page tests drive Debian's Chromium headless; the suite runs on PostgreSQL as well as
# SQLite; docker-compose (the client only) validates docker-compose.yml.
TEST_APT := chromium postgresql docker-compose
test-deps:
	@dpkg -s $(TEST_APT) >/dev/null 2>&1 || { apt-get update -q && $(APT) $(TEST_APT); }

run: $(STAMP) system-deps
	MUJOCO_GL=egl $(PY) -m app run --workers $(WORKERS)

# The whole suite, spread over every core (pytest-xdist): before a push, and in CI.
test: $(STAMP) system-deps test-deps
	MUJOCO_GL=egl $(PY) -m pytest -n auto --dist loadgroup

# The inner loop, before each commit: lint, then the tests that run neither the trainer nor a
# browser, on SQLite only (docs/layout.md, "Tests").
check: $(STAMP) system-deps
	$(PY) -m ruff check .
	MUJOCO_GL=egl $(PY) -m pytest -n auto -q -m "not slow" -k "not postgresql"

# Benchmarks print each figure beside its baseline, measured in the same run.
bench: $(STAMP) system-deps
	MUJOCO_GL=egl $(PY) -m benchmarks.trainer
	MUJOCO_GL=egl $(PY) -m benchmarks.clips
	MUJOCO_GL=egl $(PY) -m benchmarks.reward_model
	MUJOCO_GL=egl $(PY) -m benchmarks.next_clip

bench-learning: $(STAMP) system-deps
	MUJOCO_GL=egl $(PY) -m benchmarks.learning

bench-load: $(STAMP) system-deps
	MUJOCO_GL=egl $(PY) -m benchmarks.load

# The paper's human study replayed through the web app and workers (long: two 30-minute
# conditions, then training to 1 M steps; see benchmarks/study.py).
bench-study: $(STAMP) system-deps
	MUJOCO_GL=egl $(PY) -m benchmarks.study

# The dataset export (`python -m app export dataset`) of a 20,000-label study and of a 2,000-label
# one, each beside the CSV labels export: time and peak memory (see benchmarks/dataset.py).
bench-dataset: $(STAMP) system-deps
	MUJOCO_GL=egl $(PY) -m benchmarks.dataset --tracemalloc

clean:
	rm -rf $(VENV) data .pytest_cache
