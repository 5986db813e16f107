#!/bin/sh
# make-secrets.sh DIR [OPERATOR]: the secret files of compose.yaml, with fresh random passwords,
# in DIR (created, mode 0700): each file mode 0600, owned by uid 10001 (the image's gaitpref
# user; Redis's entry point reads its files as root). Passwords never reach a command line.
#   redis_worker redis_learner redis_operator redis_healthcheck   Redis ACL users' passwords
#   zenoh_users    the router's dictionary: learner, bridge, robot, operator-OPERATOR, monitor
#   zenoh_learner zenoh_bridge zenoh_robot zenoh_monitor, zenoh_operator (operator-OPERATOR's)
# OPERATOR (default lab) is GAITPREF_OPERATOR of compose.yaml. Existing files are replaced.
# As root (chown); a non-root caller gets files of its own uid, readable in the containers only
# if it is 10001.
set -eu
dir="${1:?usage: make-secrets.sh DIR [OPERATOR]}"
operator="${2:-lab}"
case "$operator" in
  *[!A-Za-z0-9._-]*|"") echo "make-secrets.sh: OPERATOR '$operator': use letters, digits, '.', '-' or '_'" >&2; exit 2 ;;
esac
umask 077
mkdir -p "$dir"
chmod 700 "$dir"
password() { od -An -tx1 -N24 /dev/urandom | tr -d ' \n'; }
for role in worker learner operator healthcheck; do
  password >"$dir/redis_$role"
done
: >"$dir/zenoh_users"
for user in learner bridge robot "operator-$operator" monitor; do
  pw="$(password)"
  printf '%s:%s\n' "$user" "$pw" >>"$dir/zenoh_users"
  case "$user" in operator-*) file=zenoh_operator ;; *) file="zenoh_$user" ;; esac
  printf '%s\n' "$pw" >"$dir/$file"
done
chmod 600 "$dir"/redis_* "$dir"/zenoh_*
if [ "$(id -u)" = 0 ]; then
  chown 10001 "$dir"/redis_* "$dir"/zenoh_*
fi
