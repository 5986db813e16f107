# gaitpref on one host (or many: point more optimizer workers at the same broker).
#
#   openssl rand -hex 24 > deploy/secrets/redis_password
#   docker-compose -p gaitpref --profile sim build
#   docker-compose -p gaitpref --profile sim up -d --scale optimizer_worker=4
#   docker-compose -p gaitpref --profile tools run --rm operator prefer --experiment experiment-1 \
#       --iteration 0 --winner A --connect tcp/router:7447 --wait-s 600
#
# One file for the world and for CI (scripts/compose-smoke.sh); only build arguments and
# environment differ (all optional; empty = the Dockerfiles' defaults):
#   GAITPREF_BASE_IMAGE     build arg BASE_IMAGE of the gaitpref image (default: Dockerfile's,
#                           pinned by digest; CI: local/debian:bookworm)
#   GAITPREF_REDIS_BASE_IMAGE  build arg REDIS_BASE_IMAGE (deploy/redis/Dockerfile)
#   GAITPREF_PIP_CERT, GAITPREF_PIP_INDEX_URL, GAITPREF_PIP_EXTRA_INDEX_URL  build args
#                           PIP_CERT, PIP_INDEX_URL, PIP_EXTRA_INDEX_URL (pip in the build)
#   GAITPREF_IMAGE_TAG      tag of the two local images (default: local)
#   GAITPREF_SECRETS_DIR    folder of the secret files (default: deploy/secrets)
#   GAITPREF_ZENOH_PUBLISH  host address:port of the router (default 127.0.0.1:7447, loopback
#                           only; `0.0.0.0:7447` for a lab network once zenoh auth is on)
#   ROBOT_ID, EXPERIMENT_ID, SIM_REAL_TIME_FACTOR, GAITPREF_CONCURRENCY,
#   GAITPREF_EXPERIMENT_MAX_ITERATIONS, GAITPREF_EXPERIMENT_TRIAL_STEPS,
#   GAITPREF_EXPERIMENT_PRESOLVE_NEXT (default true)
# Written for the Compose Specification as docker-compose v1 (>= 1.28: profiles, depends_on
# conditions) and v2 read it: no top-level `name:` (v1 rejects it; pass -p), no `version:`.
# Secrets are files mounted read-only under /run/secrets; services read them through
# GAITPREF_*_FILE variables (deploy/gaitpref-env.sh), never from the command line.
# Every numerical process uses one BLAS/OpenMP thread (OMP_NUM_THREADS=1 in the image).

x-gaitpref: &gaitpref
  build:
    context: .
    args:
      BASE_IMAGE: ${GAITPREF_BASE_IMAGE:-}
      PIP_CERT: ${GAITPREF_PIP_CERT:-}
      PIP_INDEX_URL: ${GAITPREF_PIP_INDEX_URL:-}
      PIP_EXTRA_INDEX_URL: ${GAITPREF_PIP_EXTRA_INDEX_URL:-}
  image: gaitpref:${GAITPREF_IMAGE_TAG:-local}
  restart: unless-stopped
  init: true
  secrets: [redis_password]

# Health checks are Python processes (a zenoh session, a Celery ping): every 10 s, so that a
# small host is not kept busy by them; depends_on waits for them.
# Redis databases: 0 broker and results, 1 gait cache, 2 experiment records.
x-worker-env: &worker-env
  GAITPREF_PROFILE: deployed
  GAITPREF_REDIS_PASSWORD_FILE: /run/secrets/redis_password
  GAITPREF_BROKER_URL: redis://redis:6379/0
  GAITPREF_CACHE_URL: redis://redis:6379/1

x-experiment-env: &experiment-env
  GAITPREF_EXPERIMENT_REDIS__URL: redis://redis:6379/2
  GAITPREF_EXPERIMENT_REDIS__PASSWORD_FILE: /run/secrets/redis_password
  GAITPREF_EXPERIMENT_OPTIMIZER__PROFILE: deployed
  GAITPREF_EXPERIMENT_OPTIMIZER__REDIS__URL: redis://redis:6379/0
  GAITPREF_EXPERIMENT_OPTIMIZER__REDIS__PASSWORD_FILE: /run/secrets/redis_password
  GAITPREF_EXPERIMENT_OPTIMIZER__CACHE_URL: redis://redis:6379/1

services:
  redis:
    build:
      context: deploy/redis
      args:
        REDIS_BASE_IMAGE: ${GAITPREF_REDIS_BASE_IMAGE:-}
    image: gaitpref-redis:${GAITPREF_IMAGE_TAG:-local}
    # Broker, result backend, gait cache and experiment records; AOF so records survive
    # restarts (deploy/redis/redis.conf). Not published: only the compose network reaches it.
    restart: unless-stopped
    secrets: [redis_password]
    environment:
      REDIS_PASSWORD_FILE: /run/secrets/redis_password
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "gaitpref-redis-health"]
      interval: 2s
      timeout: 3s
      retries: 30

  router:
    <<: *gaitpref
    # The zenoh router every session connects to (gaitpref router); multicast scouting off.
    command: ["router"]
    secrets: []
    environment:
      GAITPREF_ROUTER_ZENOH__LISTEN: '["tcp/0.0.0.0:7447"]'
      GAITPREF_ROUTER_CONFIG_PATH: /etc/gaitpref/zenoh/router.json5
    volumes: ["./deploy/zenoh/router.json5:/etc/gaitpref/zenoh/router.json5:ro"]
    ports: ["${GAITPREF_ZENOH_PUBLISH:-127.0.0.1:7447}:7447"]
    healthcheck:
      test: ["CMD", "gaitpref-env", "python", "-m", "services.local.router", "--check",
             "--connect", "tcp/127.0.0.1:7447", "--timeout-s", "3"]
      interval: 10s
      timeout: 90s
      retries: 30

  optimizer_worker:
    <<: *gaitpref
    # One solve per worker process; GAITPREF_CONCURRENCY processes per container (default: its
    # cores). Scale out with --scale or on other machines with the same broker (README).
    command: ["worker"]
    environment:
      <<: *worker-env
      GAITPREF_CONCURRENCY:
      # the solve time chain (services/optimizer_worker/settings.py), for slow or busy hosts
      GAITPREF_SOLVE_TIME_LIMIT_S:
      GAITPREF_VISIBILITY_TIMEOUT_S:
      GAITPREF_RECOVERY_BUDGET_S:
    stop_grace_period: 60s
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "gaitpref-env", "python", "-m", "services.local.healthcheck", "worker", "3"]
      interval: 10s
      timeout: 90s
      retries: 30

  robot_bridge:
    <<: *gaitpref
    # A zenoh router of its own on loopback, joined to the deployment's router.
    command: ["bridge", "--robot-id", "${ROBOT_ID:-amber3m-sim}",
              "--listen", "tcp/127.0.0.1:7448", "--connect", "tcp/router:7447"]
    secrets: []
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "gaitpref-env", "python", "-m", "services.local.router", "--check", "--connect",
             "tcp/router:7447", "--alive", "bridge", "--robot-id", "${ROBOT_ID:-amber3m-sim}"]
      interval: 10s
      timeout: 90s
      retries: 30

  sim_robot:
    <<: *gaitpref
    # The simulated AMBER-3M controller; on hardware the robot's own controller takes its place.
    command: ["sim-robot", "--robot-id", "${ROBOT_ID:-amber3m-sim}",
              "--connect", "tcp/router:7447",
              "--real-time-factor", "${SIM_REAL_TIME_FACTOR:-1}"]
    secrets: []
    profiles: ["sim"]
    environment:
      # stop a trial when the bridge's heartbeats are silent this long (<= 0.5 s)
      GAITPREF_BRIDGE_SIM_SUPERVISION_TIMEOUT_S:
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "gaitpref-env", "python", "-m", "services.local.router", "--check", "--connect",
             "tcp/router:7447", "--alive", "robot", "--robot-id", "${ROBOT_ID:-amber3m-sim}"]
      interval: 10s
      timeout: 90s
      retries: 30

  learner:
    <<: *gaitpref
    # The experiment service; it exits when the experiment is done (run it again to resume).
    command: ["experiment", "run", "--id", "${EXPERIMENT_ID:-experiment-1}",
              "--connect", "tcp/router:7447", "--robot-id", "${ROBOT_ID:-amber3m-sim}"]
    restart: on-failure
    environment:
      <<: *experiment-env
      GAITPREF_EXPERIMENT_PRESOLVE_NEXT: ${GAITPREF_EXPERIMENT_PRESOLVE_NEXT:-true}
      GAITPREF_EXPERIMENT_MAX_ITERATIONS:
      GAITPREF_EXPERIMENT_TRIAL_STEPS:
    depends_on:
      redis:
        condition: service_healthy
      optimizer_worker:
        condition: service_healthy
      robot_bridge:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "gaitpref-env", "python", "-m", "services.local.router", "--check", "--connect",
             "tcp/router:7447", "--experiment", "${EXPERIMENT_ID:-experiment-1}"]
      interval: 30s
      timeout: 90s
      retries: 5

  operator:
    <<: *gaitpref
    # The operator's tools, one-off: `run --rm operator prefer ...`, `... experiment show ...`.
    profiles: ["tools"]
    restart: "no"
    environment:
      <<: *experiment-env
    depends_on:
      router:
        condition: service_healthy

secrets:
  redis_password:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/redis_password

volumes:
  redis-data:
