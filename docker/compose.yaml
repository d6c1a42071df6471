# HumanEgo at scale: the Prefect server on PostgreSQL, workers serving every deployment, and the
# inbox watcher, sharing one data volume. See docker/README.md.
#   docker compose -p humanego -f docker/compose.yaml up --build --scale worker=2
# (no top-level `name:`, so that Compose v1 clients such as Debian's docker-compose accept it too)

x-humanego: &humanego
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      TORCH_VARIANT: ${TORCH_VARIANT:-cpu}
  image: humanego:${TORCH_VARIANT:-cpu}
  environment: &env
    PREFECT_API_URL: http://prefect-server:4200/api
    PREFECT_SERVER_ANALYTICS_ENABLED: "false"
    # The volume, or an object store shared with other machines (s3://bucket/prefix, plus the
    # AWS_* variables in an override file); the volume keeps each machine's local folders.
    HUMANEGO_DATA_DIR: ${HUMANEGO_DATA_DIR:-/data}
    HUMANEGO_LOCAL_DIR: /data
    HUMANEGO_DATABASE_URL: postgresql+psycopg://humanego:humanego@postgres:5432/humanego
    HUMANEGO_TASK_RUNNER: ${HUMANEGO_TASK_RUNNER:-threads}
    # Prefect's basic auth: every client reads the credentials from the secret's file.
    HUMANEGO_SERVER_AUTH_FILE: /run/secrets/prefect_auth
    MUJOCO_GL: egl
  secrets:
    - prefect_auth
  volumes:
    - data:/data
  depends_on:
    prefect-server:
      condition: service_healthy
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: humanego
      POSTGRES_PASSWORD: humanego
      POSTGRES_DB: humanego
    volumes:
      - pgdata:/var/lib/postgresql/data
      - ./postgres-init.sql:/docker-entrypoint-initdb.d/prefect.sql:ro
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U humanego"]
      interval: 5s
      retries: 20
    restart: unless-stopped

  prefect-server:
    <<: *humanego
    # The server reads its credentials from the secret, never from a command line.
    command:
      - sh
      - -c
      - PREFECT_SERVER_API_AUTH_STRING="$$(cat /run/secrets/prefect_auth)" exec prefect server start --host 0.0.0.0 --port 4200
    environment:
      <<: *env
      PREFECT_SERVER_DATABASE_CONNECTION_URL: postgresql+asyncpg://humanego:humanego@postgres:5432/prefect
      PREFECT_UI_API_URL: http://127.0.0.1:4200/api
    ports:
      - "127.0.0.1:4200:4200"  # the dashboard, on this machine only (DESIGN.md 7)
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:4200/api/health')"]
      interval: 5s
      retries: 60

  worker:
    <<: *humanego
    # Serves every deployment (ingest, preprocess, train, evaluate, nightly retrain-and-evaluate);
    # several replicas share the runs: each scheduled run starts on exactly one of them.
    command: ["python", "-c", "from flows.deployments import main; main()"]

  watcher:
    <<: *humanego
    command: ["humanego", "watch"]

secrets:
  prefect_auth:
    # One line, user:password; create it before `up` (docker/README.md), keep it out of git.
    file: ${HUMANEGO_PREFECT_AUTH_FILE:-./prefect_auth.secret}

volumes:
  data:
  pgdata:
