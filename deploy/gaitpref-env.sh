#!/bin/sh
# Container entry point: secrets come from files, never from the command line.
# For every variable GAITPREF_<NAME>_FILE=<path> it exports GAITPREF_<NAME> with the file's
# content (trailing newline stripped), then runs its arguments. E.g. compose mounts the worker's
# Redis password as /run/secrets/redis_worker and sets GAITPREF_REDIS_PASSWORD_FILE to it.
# A setting that is itself a path the service reads (the router's GAITPREF_ROUTER_USERS_FILE)
# must not pass through here: compose runs the router without this entry point.
set -eu
for var in $(env | sed -n 's/^\(GAITPREF_[A-Z0-9_]*\)_FILE=.*/\1/p'); do
  eval "path=\${${var}_FILE}"
  if [ ! -r "$path" ]; then
    echo "gaitpref-env: ${var}_FILE=$path is not a readable file" \
      "(mount the secret there, readable by uid $(id -u))" >&2
    exit 78
  fi
  value="$(cat "$path")"
  export "$var=$value"
  unset "${var}_FILE"
done
exec "$@"
