# One image for the web app, the trainer and migrations.
FROM python:3.11-slim-bookworm
# g++: torch.compile's CPU backend builds PPO's compiled loss with it (trainer/rl/ppo_update.py).
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1-mesa-dri libgles2 g++ \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /srv
COPY pyproject.toml README.md alembic.ini ./
COPY app app
COPY run_settings run_settings
COPY trainer trainer
COPY frontend frontend
COPY migrations migrations
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch>=2.2,<3" \
    && pip install --no-cache-dir ".[postgres]"
ENV MUJOCO_GL=egl DATA_DIR=/data HOST=0.0.0.0 PORT=8000
EXPOSE 8000
CMD ["python", "-m", "app", "serve"]
