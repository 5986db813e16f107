#!/bin/sh
# Health check: a PING as the healthcheck user (PING is all it may do; password from its secret
# file, through the environment, never argv).
set -eu
REDISCLI_AUTH="$(cat "${REDIS_SECRETS_DIR:-/run/secrets}/redis_healthcheck")"
export REDISCLI_AUTH
[ "$(redis-cli --no-auth-warning -h 127.0.0.1 --user healthcheck ping)" = PONG ]
