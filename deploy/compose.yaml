# jouleplan on several replicas: PostgreSQL 16, two jouleplan replicas built from the
# project's Dockerfile on that one database, and nginx in front (round-robin). See README.md in
# this folder for what each setting does; this file has not been run (no container engine on
# the machines it was written on).
#
#   cd deploy
#   export POSTGRES_PASSWORD=$(openssl rand -hex 24)   # letters and digits: it goes into a URL
#   export JOULEPLAN_API_KEYS=$(openssl rand -hex 24)  # comma-separated for several keys
#   docker compose up -d --build
#   curl -s http://127.0.0.1:8080/readyz
#   curl -s http://127.0.0.1:8080/v1/robots -H "authorization: Bearer $JOULEPLAN_API_KEYS"
#
# Optional settings (environment or an .env file beside this one), with their defaults:
# JOULEPLAN_PUBLISH (127.0.0.1:8080: where nginx listens on the host), JOULEPLAN_PLAN_WORKERS
# (2), JOULEPLAN_CPUS (2: CPUs per replica), JOULEPLAN_TRAIN_WORKERS (1), JOULEPLAN_DB_POOL_SIZE
# (8), JOULEPLAN_JOB_LEASE (30s), JOULEPLAN_REQUEST_TIMEOUT (120s), JOULEPLAN_BODY_LIMIT (16MiB),
# JOULEPLAN_MAX_QUEUED_JOBS (16), RUST_LOG (info), POSTGRES_MAX_CONNECTIONS (100).

name: jouleplan

# What both replicas share; each adds its own name to the database URL (application_name, as
# pg_stat_activity shows it).
x-jouleplan-environment: &jouleplan-environment
  JOULEPLAN_API_KEYS: ${JOULEPLAN_API_KEYS:?set JOULEPLAN_API_KEYS (comma-separated API keys)}
  JOULEPLAN_PLAN_WORKERS: ${JOULEPLAN_PLAN_WORKERS:-2}
  JOULEPLAN_TRAIN_WORKERS: ${JOULEPLAN_TRAIN_WORKERS:-1}
  JOULEPLAN_DB_POOL_SIZE: ${JOULEPLAN_DB_POOL_SIZE:-8}
  # A running training job's lease (renewed every third of it); another replica takes the job
  # over once it expires.
  JOULEPLAN_JOB_LEASE: ${JOULEPLAN_JOB_LEASE:-30s}
  JOULEPLAN_REQUEST_TIMEOUT: ${JOULEPLAN_REQUEST_TIMEOUT:-120s}
  JOULEPLAN_BODY_LIMIT: ${JOULEPLAN_BODY_LIMIT:-16MiB}
  JOULEPLAN_MAX_QUEUED_JOBS: ${JOULEPLAN_MAX_QUEUED_JOBS:-16}
  JOULEPLAN_LOG_FORMAT: json
  RUST_LOG: ${RUST_LOG:-info}

x-jouleplan: &jouleplan
  # Both services name the same image: the second build is served from the layer cache.
  build:
    context: ..
    dockerfile: Dockerfile
  image: jouleplan:local
  restart: unless-stopped
  cpus: ${JOULEPLAN_CPUS:-2}
  depends_on:
    db:
      condition: service_healthy
  # Readiness, not liveness: /readyz answers 200 only while the database answers and takes a
  # one-row write. The image has no curl, so bash's /dev/tcp sends the request (the image's
  # own HEALTHCHECK, `jouleplan healthcheck`, probes /healthz only).
  healthcheck:
    test:
      - CMD
      - bash
      - -c
      - 'exec 3<>/dev/tcp/127.0.0.1/8080 && printf "GET /readyz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n" >&3 && read -r _ status _ <&3 && [ "$$status" = 200 ]'
    interval: 10s
    timeout: 5s
    retries: 3
    start_period: 30s
  # SIGTERM: in-flight requests are answered, running training jobs go back to the queue.
  stop_grace_period: 60s

services:
  db:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: jouleplan
      POSTGRES_DB: jouleplan
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (letters and digits)}
    command: ["postgres", "-c", "max_connections=${POSTGRES_MAX_CONNECTIONS:-100}"]
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "jouleplan", "-d", "jouleplan"]
      interval: 5s
      timeout: 5s
      retries: 10
    # Not published: only the replicas (and `docker compose exec db ...`) reach it.

  jouleplan-a:
    <<: *jouleplan
    environment:
      <<: *jouleplan-environment
      JOULEPLAN_DB: postgres://jouleplan:${POSTGRES_PASSWORD}@db:5432/jouleplan?application_name=jouleplan-a

  jouleplan-b:
    <<: *jouleplan
    environment:
      <<: *jouleplan-environment
      JOULEPLAN_DB: postgres://jouleplan:${POSTGRES_PASSWORD}@db:5432/jouleplan?application_name=jouleplan-b

  lb:
    image: nginx:1.27
    restart: unless-stopped
    depends_on:
      jouleplan-a:
        condition: service_healthy
      jouleplan-b:
        condition: service_healthy
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "${JOULEPLAN_PUBLISH:-127.0.0.1:8080}:8080"

volumes:
  pgdata:
