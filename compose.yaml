# gaitpref on one host (or many: point more optimizer workers at the same broker).
#
#   sudo deploy/make-secrets.sh deploy/secrets lab   # secret files, 0600, owner uid 10001
#   docker-compose -p gaitpref --profile sim build
#   docker-compose -p gaitpref --profile sim up -d --scale optimizer_worker=4
#   docker-compose -p gaitpref --profile tools run --rm operator prefer --experiment experiment-1 \
#       --iteration 0 --winner A --operator lab --connect tcp/router:7447 --wait-s 600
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
#                           only; `0.0.0.0:7447` for a lab network: every session authenticates,
#                           TLS when configured, README "Security")
#   GAITPREF_OPERATOR       the operator of the `operator` tools (zenoh user operator-<name>, may
#                           answer only EXPERIMENT_ID; default lab)
#   ROBOT_ID, EXPERIMENT_ID, SIM_REAL_TIME_FACTOR, GAITPREF_CONCURRENCY,
#   GAITPREF_EXPERIMENT_MAX_ITERATIONS, GAITPREF_EXPERIMENT_TRIAL_STEPS,
#   GAITPREF_EXPERIMENT_PRESOLVE_NEXT (default true)
# Written for the Compose Specification as docker-compose v1 (>= 1.28: profiles, depends_on
# conditions) and v2 read it: no top-level `name:` (v1 rejects it; pass -p), no `version:`.
# Secrets are files mounted read-only under /run/secrets, each service only its own; services
# read them through GAITPREF_*_FILE variables (deploy/gaitpref-env.sh), never from the command
# line. Files in GAITPREF_SECRETS_DIR, mode 0600, owned by uid 10001 (the image's gaitpref user;
# Redis's entry point reads its four as root, then drops to the redis user):
#   redis_worker redis_learner redis_operator redis_healthcheck   Redis ACL users' passwords
#       (deploy/redis/users.acl: what each role may do)
#   zenoh_users   the router's user:password lines: learner, bridge, robot, operator-<name>,
#       monitor;  zenoh_learner zenoh_bridge zenoh_robot zenoh_operator zenoh_monitor: each
#       user's password (zenoh_operator: operator-$GAITPREF_OPERATOR's)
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

# Health checks are Python processes (a zenoh session as the `monitor` user, a heartbeat key):
# every 10 s, so that a small host is not kept busy by them; depends_on waits for them.
x-check-timing: &check-timing
  interval: 10s
  timeout: 90s
  retries: 30

x-check-env: &check-env
  GAITPREF_CHECK_ZENOH__USERNAME: monitor
  GAITPREF_CHECK_ZENOH__PASSWORD_FILE: /run/secrets/zenoh_monitor

# Redis databases: 0 broker and results, 1 gait cache, 2 experiment records; one ACL user per
# role (deploy/redis/users.acl), the default user off.
x-worker-env: &worker-env
  GAITPREF_PROFILE: deployed
  GAITPREF_REDIS__USERNAME: worker
  GAITPREF_REDIS_PASSWORD_FILE: /run/secrets/redis_worker
  GAITPREF_BROKER_URL: redis://redis:6379/0
  GAITPREF_CACHE_URL: redis://redis:6379/1

x-experiment-env: &experiment-env
  <<: *check-env
  GAITPREF_EXPERIMENT_REDIS__URL: redis://redis:6379/2
  GAITPREF_EXPERIMENT_REDIS__USERNAME: learner
  GAITPREF_EXPERIMENT_REDIS__PASSWORD_FILE: /run/secrets/redis_learner
  GAITPREF_EXPERIMENT_OPTIMIZER__PROFILE: deployed
  GAITPREF_EXPERIMENT_OPTIMIZER__REDIS__URL: redis://redis:6379/0
  GAITPREF_EXPERIMENT_OPTIMIZER__REDIS__USERNAME: learner
  GAITPREF_EXPERIMENT_OPTIMIZER__REDIS__PASSWORD_FILE: /run/secrets/redis_learner
  GAITPREF_EXPERIMENT_OPTIMIZER__CACHE_URL: redis://redis:6379/1
  GAITPREF_EXPERIMENT_ZENOH__USERNAME: learner
  GAITPREF_EXPERIMENT_ZENOH__PASSWORD_FILE: /run/secrets/zenoh_learner

services:
  redis:
    build:
      context: deploy/redis
      args:
        REDIS_BASE_IMAGE: ${GAITPREF_REDIS_BASE_IMAGE:-}
    image: gaitpref-redis:${GAITPREF_IMAGE_TAG:-local}
    # Broker, result backend, gait cache and experiment records; AOF so records survive
    # restarts, maxmemory with noeviction (deploy/redis/redis.conf); the ACL users of
    # deploy/redis/users.acl with the passwords of the four secrets. Not published: only the
    # compose network reaches it.
    restart: unless-stopped
    secrets: [redis_worker, redis_learner, redis_operator, redis_healthcheck]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "gaitpref-redis-health"]
      interval: 2s
      timeout: 3s
      retries: 30

  router:
    <<: *gaitpref
    # The zenoh router every session connects to (gaitpref router); multicast scouting off.
    # Every session authenticates (zenoh_users); the ACL (shared/zenoh_acl.py) lets each user
    # publish only its role's keys, operator-$GAITPREF_OPERATOR only EXPERIMENT_ID's answers.
    # Not through gaitpref-env: GAITPREF_ROUTER_USERS_FILE is the path the router reads (the
    # entry point would turn it into the file's content); the passwords stay in the files.
    entrypoint: ["gaitpref"]
    command: ["router"]
    secrets: [zenoh_users, zenoh_monitor]
    environment:
      <<: *check-env
      GAITPREF_ROUTER_ZENOH__LISTEN: '["tcp/0.0.0.0:7447"]'
      GAITPREF_ROUTER_CONFIG_PATH: /etc/gaitpref/zenoh/router.json5
      GAITPREF_ROUTER_USERS_FILE: /run/secrets/zenoh_users
      GAITPREF_ROUTER_ACCESS: >-
        {"robot_ids": ["${ROBOT_ID:-amber3m-sim}"],
         "operators": {"${GAITPREF_OPERATOR:-lab}": ["${EXPERIMENT_ID:-experiment-1}"]}}
    volumes: ["./deploy/zenoh/router.json5:/etc/gaitpref/zenoh/router.json5:ro"]
    ports: ["${GAITPREF_ZENOH_PUBLISH:-127.0.0.1:7447}:7447"]
    healthcheck:
      test: ["CMD", "python", "-m", "services.local.router", "--check",
             "--connect", "tcp/127.0.0.1:7447", "--timeout-s", "3"]
      <<: *check-timing

  optimizer_worker:
    <<: *gaitpref
    # One solve per worker process; GAITPREF_CONCURRENCY processes per container (default: its
    # cores). Scale out with --scale or on other machines with the same broker (README).
    command: ["worker"]
    secrets: [redis_worker]
    environment:
      <<: *worker-env
      GAITPREF_CONCURRENCY:
      # the solve time chain (services/optimizer_worker/settings.py), for slow or busy hosts
      GAITPREF_SOLVE_TIME_LIMIT_S:
      # the largest slowdown (wall / CPU time) at which a solve keeps its whole budget
      GAITPREF_MAX_SLOWDOWN:
      GAITPREF_VISIBILITY_TIMEOUT_S:
      # a killed worker's tasks are re-queued once its lease lapsed (redelivery time)
      GAITPREF_LEASE_TTL_S:
      GAITPREF_RECOVERY_BUDGET_S:
    stop_grace_period: 60s
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      # the worker's heartbeat key (no Celery remote control: workers answer only revoke)
      test: ["CMD", "gaitpref-env", "python", "-m", "services.local.healthcheck", "worker"]
      <<: *check-timing

  robot_bridge:
    <<: *gaitpref
    # A client of the deployment's router, as the `bridge` user.
    command: ["bridge", "--robot-id", "${ROBOT_ID:-amber3m-sim}", "--connect", "tcp/router:7447"]
    secrets: [zenoh_bridge, zenoh_monitor]
    environment:
      <<: *check-env
      GAITPREF_BRIDGE_ZENOH__MODE: client
      GAITPREF_BRIDGE_ZENOH__LISTEN: "[]"
      GAITPREF_BRIDGE_ZENOH__USERNAME: bridge
      GAITPREF_BRIDGE_ZENOH__PASSWORD_FILE: /run/secrets/zenoh_bridge
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "gaitpref-env", "python", "-m", "services.local.router", "--check", "--connect",
             "tcp/router:7447", "--alive", "bridge", "--robot-id", "${ROBOT_ID:-amber3m-sim}"]
      <<: *check-timing

  sim_robot:
    <<: *gaitpref
    # The simulated AMBER-3M controller; on hardware the robot's own controller takes its place.
    command: ["sim-robot", "--robot-id", "${ROBOT_ID:-amber3m-sim}",
              "--connect", "tcp/router:7447",
              "--real-time-factor", "${SIM_REAL_TIME_FACTOR:-1}"]
    secrets: [zenoh_robot, zenoh_monitor]
    profiles: ["sim"]
    environment:
      <<: *check-env
      GAITPREF_BRIDGE_SIM_ZENOH__USERNAME: robot
      GAITPREF_BRIDGE_SIM_ZENOH__PASSWORD_FILE: /run/secrets/zenoh_robot
      # stop a trial when the bridge's heartbeats are silent this long (<= 0.5 s)
      GAITPREF_BRIDGE_SIM_SUPERVISION_TIMEOUT_S:
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "gaitpref-env", "python", "-m", "services.local.router", "--check", "--connect",
             "tcp/router:7447", "--alive", "robot", "--robot-id", "${ROBOT_ID:-amber3m-sim}"]
      <<: *check-timing

  learner:
    <<: *gaitpref
    # The experiment service; it exits when the experiment is done (run it again to resume).
    command: ["experiment", "run", "--id", "${EXPERIMENT_ID:-experiment-1}",
              "--connect", "tcp/router:7447", "--robot-id", "${ROBOT_ID:-amber3m-sim}"]
    restart: on-failure
    secrets: [redis_learner, zenoh_learner, zenoh_monitor]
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
    # The operator's tools, one-off: `run --rm operator prefer ...`, `... experiment show ...`:
    # zenoh user operator-$GAITPREF_OPERATOR (its own preference key), Redis user operator
    # (reads the experiment records, nothing else).
    profiles: ["tools"]
    restart: "no"
    secrets: [redis_operator, zenoh_operator, zenoh_monitor]
    environment:
      <<: *check-env
      GAITPREF_EXPERIMENT_REDIS__URL: redis://redis:6379/2
      GAITPREF_EXPERIMENT_REDIS__USERNAME: operator
      GAITPREF_EXPERIMENT_REDIS__PASSWORD_FILE: /run/secrets/redis_operator
      GAITPREF_EXPERIMENT_ZENOH__USERNAME: operator-${GAITPREF_OPERATOR:-lab}
      GAITPREF_EXPERIMENT_ZENOH__PASSWORD_FILE: /run/secrets/zenoh_operator
    depends_on:
      router:
        condition: service_healthy

secrets:
  redis_worker:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/redis_worker
  redis_learner:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/redis_learner
  redis_operator:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/redis_operator
  redis_healthcheck:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/redis_healthcheck
  zenoh_users:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/zenoh_users
  zenoh_learner:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/zenoh_learner
  zenoh_bridge:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/zenoh_bridge
  zenoh_robot:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/zenoh_robot
  zenoh_operator:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/zenoh_operator
  zenoh_monitor:
    file: ${GAITPREF_SECRETS_DIR:-./deploy/secrets}/zenoh_monitor

volumes:
  redis-data:
