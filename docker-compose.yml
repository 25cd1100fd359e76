# PostgreSQL, the web app and scalable trainer workers:
#   docker compose up --scale trainer=4
# Workers claim runs from the database; checkpoints live on a shared volume so any worker
# can resume any run. Trainer hosts with an NVIDIA GPU render clips on it (EGL on the NVIDIA
# driver): add -f docker-compose.gpu.yml.

x-app: &app
  build: .
  image: rbrl-studio:latest
  environment:
    DATABASE_URL: postgresql+psycopg://rbrl:rbrl@postgres:5432/rbrl
    DATA_DIR: /data
    MUJOCO_GL: egl
  volumes:
    - rbrl-data:/data

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: rbrl
      POSTGRES_PASSWORD: rbrl
      POSTGRES_DB: rbrl
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U rbrl -d rbrl"]
      interval: 2s
      timeout: 5s
      retries: 30

  migrate:
    <<: *app
    command: ["python", "-m", "app", "migrate"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  web:
    <<: *app
    command: ["python", "-m", "uvicorn", "--factory", "app.main:create_app", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      DATABASE_URL: postgresql+psycopg://rbrl:rbrl@postgres:5432/rbrl
      DATA_DIR: /data
      # Set it here or in a .env file; without it, a password is generated and logged once.
      RESEARCHER_PASSWORD: ${RESEARCHER_PASSWORD:-}
    ports:
      - "8000:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully

  trainer:
    <<: *app
    command: ["python", "-m", "trainer"]
    stop_grace_period: 60s
    depends_on:
      migrate:
        condition: service_completed_successfully

volumes:
  postgres-data:
  rbrl-data:
