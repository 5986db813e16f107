# gaitpref on one host (or many: point more optimizer workers at the same broker).
#   REDIS_PASSWORD=... docker compose up --build --scale optimizer_worker=4
# Every service runs the same image (Dockerfile); numerical processes use one BLAS thread each.
name: gaitpref

x-gaitpref: &gaitpref
  build: .
  image: gaitpref:latest
  restart: unless-stopped
  depends_on:
    redis:
      condition: service_healthy
    zenoh:
      condition: service_started

x-redis-env: &redis-env
  OMP_NUM_THREADS: "1"
  GAITPREF_PROFILE: deployed
  GAITPREF_REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD}
  GAITPREF_BROKER_URL: redis://redis:6379/0
  GAITPREF_CACHE_URL: redis://redis:6379/1

services:
  redis:
    image: redis:7-alpine
    # Broker, result backend, gait cache and experiment records; AOF so records survive restarts.
    command: ["redis-server", "--requirepass", "${REDIS_PASSWORD:?set REDIS_PASSWORD}",
              "--appendonly", "yes", "--save", "60 1"]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD-SHELL", "redis-cli -a \"$$REDIS_PASSWORD\" --no-auth-warning ping | grep -q PONG"]
      interval: 5s
      retries: 10
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD}

  zenoh:
    # The zenoh router every session connects to; multicast scouting off (containers).
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--cfg", "scouting/multicast/enabled:false"]
    ports: ["7447:7447"]

  optimizer_worker:
    <<: *gaitpref
    # One worker process per core of its container's host; scale out with --scale or on other
    # machines with the same broker URL (README, "Scaling the optimizer workers").
    command: ["worker"]
    environment:
      <<: *redis-env
    stop_grace_period: 60s

  robot_bridge:
    <<: *gaitpref
    command: ["bridge", "--robot-id", "${ROBOT_ID:-amber3m-sim}",
              "--listen", "tcp/0.0.0.0:7448", "--connect", "tcp/zenoh:7447"]
    environment:
      OMP_NUM_THREADS: "1"

  sim_robot:
    <<: *gaitpref
    # The simulated AMBER-3M controller; on hardware the robot's own controller takes its place.
    command: ["sim-robot", "--robot-id", "${ROBOT_ID:-amber3m-sim}",
              "--connect", "tcp/zenoh:7447", "--real-time-factor", "1"]
    environment:
      OMP_NUM_THREADS: "1"
    profiles: ["sim"]

  learner:
    <<: *gaitpref
    command: ["experiment", "run", "--id", "${EXPERIMENT_ID:-experiment-1}",
              "--redis", "redis://:${REDIS_PASSWORD}@redis:6379/2",
              "--broker", "redis://:${REDIS_PASSWORD}@redis:6379/0",
              "--connect", "tcp/zenoh:7447", "--robot-id", "${ROBOT_ID:-amber3m-sim}",
              "--presolve-next"]
    environment:
      <<: *redis-env

volumes:
  redis-data:
