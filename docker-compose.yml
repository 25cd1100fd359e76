# PostgreSQL, the web app behind an HTTPS proxy (Caddy), and scalable trainer workers:
#   SITE_ADDRESS=study.lab.example RESEARCHER_PASSWORD=... docker compose up --scale trainer=4
# Only the proxy is published (443 HTTPS, 80 redirecting to it); the web app's plain HTTP stays
# on the compose network, and it believes X-Forwarded-* from the proxy's fixed address only.
# Workers claim runs from the database and keep checkpoints there (CHECKPOINT_STORE=database),
# so any worker on any host can resume any run; rbrl-data is each host's own cache, never
# shared and safe to lose (docs/scaling.md). Trainer hosts with an NVIDIA GPU render clips on it (EGL on the NVIDIA
# driver): add -f docker-compose.gpu.yml.

x-app: &app
  build: .
  image: rbrl-studio:latest
  environment:
    DATABASE_URL: postgresql+psycopg://rbrl:rbrl@postgres:5432/rbrl
    DATA_DIR: /data
    CHECKPOINT_STORE: database  # the default, said here: rbrl-data below is only a cache
    MUJOCO_GL: egl
  volumes:
    - rbrl-data:/data  # per host: the newest checkpoint unpacked, and temporary files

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
    # `serve` starts uvicorn with --forwarded-allow-ips from TRUSTED_PROXIES (app/__main__.py).
    command: ["python", "-m", "app", "serve"]
    environment:
      DATABASE_URL: postgresql+psycopg://rbrl:rbrl@postgres:5432/rbrl
      DATA_DIR: /data
      HOST: 0.0.0.0
      PORT: "8000"
      PUBLIC_URL: https://${SITE_ADDRESS:-localhost}
      TRUSTED_PROXIES: 172.30.250.2  # the proxy's address below, and nobody else's
      COOKIE_SECURE: "true"
      # Set it here or in a .env file; without it, a password is generated and logged once.
      RESEARCHER_PASSWORD: ${RESEARCHER_PASSWORD:-}
    expose:
      - "8000"
    depends_on:
      migrate:
        condition: service_completed_successfully

  proxy:
    image: caddy:2
    environment:
      SITE_ADDRESS: ${SITE_ADDRESS:-localhost}
    ports:
      - "80:80"
      - "443:443"
      - "443:443/udp"
    volumes:
      - ./Caddyfile:/etc/caddy/Caddyfile:ro
      - caddy-data:/data  # certificates and keys: keep them across restarts
      - caddy-config:/config
    networks:
      default:
        ipv4_address: 172.30.250.2
    depends_on:
      - web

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
  caddy-data:
  caddy-config:

networks:
  default:
    ipam:
      config:
        - subnet: 172.30.250.0/24  # fixed, so that the proxy's address (above) is known
