#!/usr/bin/env bash
# Smoke test of the compose stack with a real Docker engine (CI runs it from scripts/test.sh).
#
# Builds the images (on the local Debian base unless GAITPREF_BASE_IMAGE is given), brings up
# Redis, the zenoh router, 2 optimizer workers, the bridge, the simulated robot and the
# experiment service (3 iterations), SIGKILLs a worker container in the middle of a solve,
# answers every prompt with `gaitpref prefer` from one-off operator containers, and checks that
# the experiment finished with every gait solved and the killed worker's task solved by the
# other; then that the zenoh router refuses an unauthenticated session and drops an operator's
# answer for another experiment (or under another operator's name). Secrets: fresh random ones
# (deploy/make-secrets.sh) in a temporary folder, 0600, never on a command line. `down -v` at
# the end, whatever happened; exit 0 only if every step passed.
#
# As root on a Debian machine: installs docker.io, docker-compose and debootstrap if missing,
# starts dockerd if none runs (and stops it at the end, by pid). Same compose.yaml as the world:
# only build arguments and environment differ. Knobs (environment):
#   GAITPREF_BASE_IMAGE, GAITPREF_REDIS_BASE_IMAGE  base images (default: local/debian:bookworm,
#       built by scripts/docker-base-image.sh, cached: debootstrap only when it is missing)
#   GAITPREF_SMOKE_KEEP_IMAGES=0  also remove the built images at the end (default: keep, cache)
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

project="gaitpref-smoke"
local_base="local/debian:bookworm"
export GAITPREF_BASE_IMAGE="${GAITPREF_BASE_IMAGE:-$local_base}"
export GAITPREF_REDIS_BASE_IMAGE="${GAITPREF_REDIS_BASE_IMAGE:-$local_base}"
export GAITPREF_IMAGE_TAG="${GAITPREF_IMAGE_TAG:-smoke}"
export EXPERIMENT_ID="smoke-$(date +%s)"
export ROBOT_ID="amber3m-smoke"
# the robot in real time (as hardware; a robot at full speed starves a busy host), with the
# longest supervision timeout the robot accepts
export SIM_REAL_TIME_FACTOR=1 GAITPREF_BRIDGE_SIM_SUPERVISION_TIMEOUT_S=0.5
export GAITPREF_CONCURRENCY=1
# Room for a solve on a busy CI host (12 CPU seconds by default; a worker's first task also
# builds the NLP, 87 s on a loaded 2-core host), its wall time bounded by the budget itself
# (max slowdown 1); the chain solve < task limit (+14 s) < visibility timeout (the backstop; the
# killed worker's task is re-queued once its 10 s lease lapses) <= recovery budget.
export GAITPREF_SOLVE_TIME_LIMIT_S=150 GAITPREF_MAX_SLOWDOWN=1 GAITPREF_VISIBILITY_TIMEOUT_S=170 \
  GAITPREF_RECOVERY_BUDGET_S=175
export GAITPREF_EXPERIMENT_MAX_ITERATIONS=3
export GAITPREF_EXPERIMENT_TRIAL_STEPS=10
export GAITPREF_EXPERIMENT_PRESOLVE_NEXT=false   # only the solves each iteration needs
export GAITPREF_ZENOH_PUBLISH="127.0.0.1:"   # loopback, an ephemeral host port: no clash
export GAITPREF_OPERATOR=smoke   # zenoh user operator-smoke, may answer EXPERIMENT_ID only
workdir="$(mktemp -d /tmp/gaitpref-smoke.XXXXXX)"
export GAITPREF_SECRETS_DIR="$workdir/secrets"

dockerd_pid=""
stack_up=0
declare -a step_names=() step_results=() step_seconds=()
killed_task=""
killed_container=""

log() { printf '%s [smoke] %s\n' "$(date -u +%H:%M:%S)" "$*" >&2; }
# (an array as well: `timeout` runs a command, not a shell function)
compose_cmd=(docker-compose -p "$project" --profile sim --profile tools)
compose() { "${compose_cmd[@]}" "$@"; }

# step NAME FUNCTION: run one step, time it, record PASS/FAIL/SKIP (a function returning 3).
step() {
  local name="$1" fn="$2" start=$SECONDS rc
  log "== $name"
  "$fn"
  rc=$?
  step_names+=("$name")
  step_seconds+=($((SECONDS - start)))
  case $rc in
    0) step_results+=(PASS) ;;
    3) step_results+=(SKIP) ;;
    *) step_results+=(FAIL); log "step '$name' failed (status $rc)"; return 1 ;;
  esac
}

# ---- steps ------------------------------------------------------------------------------------
ensure_tools() {
  # docker.io brings docker, containerd, runc, iptables and tini (docker-init)
  bash scripts/apt-install.sh docker.io:dockerd docker-compose:docker-compose \
    debootstrap:debootstrap
}

ensure_dockerd() {
  if docker info >/dev/null 2>&1; then
    log "a Docker engine runs already"
    return 0
  fi
  log "starting dockerd (log: $workdir/dockerd.log)"
  dockerd --storage-driver=overlay2 >"$workdir/dockerd.log" 2>&1 &
  dockerd_pid=$!
  for _ in $(seq 1 60); do
    docker info >/dev/null 2>&1 && return 0
    kill -0 "$dockerd_pid" 2>/dev/null || break
    sleep 1
  done
  tail -n 20 "$workdir/dockerd.log" >&2
  return 1
}

base_image() {
  local img
  for img in "$GAITPREF_BASE_IMAGE" "$GAITPREF_REDIS_BASE_IMAGE"; do
    if [ "$img" = "$local_base" ]; then
      bash scripts/docker-base-image.sh "$local_base" || return 1
    fi
  done
}

secrets() {
  chmod 700 "$workdir" || return 1
  # Redis ACL users' and zenoh users' passwords, 0600, owned by the image's gaitpref user
  sh deploy/make-secrets.sh "$GAITPREF_SECRETS_DIR" "$GAITPREF_OPERATOR"
}

build_images() {
  # pip inside the build trusts the host's CA bundle (TLS-intercepting proxies)
  mkdir -p .docker-build
  if [ -z "${GAITPREF_PIP_CERT:-}" ] && [ -r /etc/ssl/certs/ca-certificates.crt ]; then
    cp /etc/ssl/certs/ca-certificates.crt .docker-build/ca-certificates.crt || return 1
    export GAITPREF_PIP_CERT=/tmp/build/ca-certificates.crt
  fi
  # one build per image: every gaitpref service shares the router's image
  compose build redis router >"$workdir/build.log" 2>&1 || { tail -n 40 "$workdir/build.log" >&2; return 1; }
}

stack_up() {
  stack_up=1
  compose up -d --no-build --scale optimizer_worker=2 \
    redis router optimizer_worker robot_bridge sim_robot learner || return 1
  compose ps
}

worker_containers() { compose ps -q optimizer_worker; }

# The first worker that received a solve it has not finished: SIGKILL its container.
kill_worker_mid_solve() {
  local deadline=$((SECONDS + 180)) c logs received done_ids
  while [ $SECONDS -lt $deadline ]; do
    for c in $(worker_containers); do
      logs="$(docker logs "$c" 2>&1)"
      received="$(sed -n 's/.*Task [^[]*\[\([0-9a-f-]*\)\] received.*/\1/p' <<<"$logs")"
      done_ids="$(sed -n 's/.*Task [^[]*\[\([0-9a-f-]*\)\] \(succeeded\|failed\|raised\).*/\1/p' <<<"$logs")"
      for t in $received; do
        if ! grep -qx "$t" <<<"$done_ids"; then
          docker kill -s KILL "$c" >/dev/null || return 1
          killed_task="$t"
          killed_container="$c"
          log "SIGKILLed worker container ${c:0:12} while it solved task $t"
          return 0
        fi
      done
    done
    sleep 0.5
  done
  log "no worker received a solve within 180 s"
  return 1
}

# Answer the prompt of iteration $1 with `gaitpref prefer` in a one-off operator container.
prefer_iteration() {
  local i="$1" out rc
  if [ "$(docker inspect -f '{{.State.Running}}' "$(compose ps -q learner)")" != true ]; then
    log "the experiment service has ended: no prompt for iteration $i (the record tells why)"
    return 0
  fi
  out="$(timeout 600 "${compose_cmd[@]}" \
    run --rm -T --no-deps operator prefer --experiment "$EXPERIMENT_ID" \
    --iteration "$i" --winner A --operator smoke --reason "compose smoke" \
    --connect tcp/router:7447 --wait-s 400 --timeout-s 30 2>&1)"
  rc=$?
  printf '%s\n' "$out" | tail -n 5 >&2
  if [ $rc -eq 0 ]; then
    return 0
  fi
  if [ $rc -eq 2 ] && grep -q "needs no answer" <<<"$out"; then
    log "iteration $i was told without an operator (fewer than two gaits walked)"
    return 0
  fi
  return 1
}
prefer_0() { prefer_iteration 0; }
prefer_1() { prefer_iteration 1; }
prefer_2() { prefer_iteration 2; }

experiment_finished() {
  local c status
  c="$(compose ps -q learner)"
  status="$(timeout 300 docker wait "$c")" || { log "the experiment service did not exit"; return 1; }
  log "experiment service exited with status $status"
  [ "$status" = 0 ]
}

check_record() {
  timeout 180 "${compose_cmd[@]}" \
    run --rm -T --no-deps operator experiment show --id "$EXPERIMENT_ID" --json \
    >"$workdir/record.json" 2>"$workdir/record.err" || { cat "$workdir/record.err" >&2; return 1; }
  python3 - "$workdir/record.json" "$GAITPREF_EXPERIMENT_MAX_ITERATIONS" <<'EOF'
import json, sys
text = open(sys.argv[1]).read()
record = json.loads(text[text.index("{"):])
want = int(sys.argv[2])
problems = []
if record["status"] != "finished":
    problems.append(f"status {record['status']!r}, not 'finished'")
told = [it for it in record["iterations"] if it["phase"] == "told"]
if len(told) != want:
    problems.append(f"{len(told)} iterations told, not {want}")
for it in record["iterations"]:
    for t in it["trials"]:
        if t["solve_status"] != "solved":
            problems.append(f"iteration {it['iteration']} slot {t['slot']}: solve "
                            f"{t['solve_status']} ({t.get('solve_message', '')})")
answered = [it["iteration"] for it in record["iterations"] if it.get("preference")]
if not answered:
    problems.append("no iteration was answered by the operator container")
for it in record["iterations"]:
    print(f"record: iteration {it['iteration']} {it['phase']}: " + "; ".join(
        f"{t['slot']} {t['solve_status']}"
        + (f" walked={t['summary'].get('walked')}" if t.get("summary") else "")
        + (f" not run: {t['not_run_reason'][:120]}" if t.get("not_run_reason") else "")
        for t in it["trials"]), file=sys.stderr)
for p in problems:
    print("record:", p, file=sys.stderr)
print(f"record: {record['status']}, {len(told)} iterations told, iterations {answered} "
      f"answered by the operator container, "
      f"{sum(len(it['trials']) for it in record['iterations'])} gaits", file=sys.stderr)
sys.exit(1 if problems else 0)
EOF
}

killed_task_redone() {
  local c
  for c in $(worker_containers); do
    [ "$c" = "$killed_container" ] && continue
    # grep reads the whole log (no -q): with pipefail, grep -q exiting at the first match
    # made docker logs die of SIGPIPE and the pipeline fail although the task was there
    if docker logs "$c" 2>&1 | grep -F "[$killed_task] succeeded" >/dev/null; then
      log "task $killed_task of the killed worker was solved by ${c:0:12}"
      return 0
    fi
  done
  log "task $killed_task of the killed worker was not solved by another worker"
  return 1
}

# The locked-down router (zenoh_users, the ACL of shared/zenoh_acl.py), from a client container:
# 1. `gaitpref router --check` without credentials is refused (exit UNAVAILABLE, 4), the same
#    check as the monitor user passes;
# 2. an authenticated operator's answers for another experiment, or under another operator's
#    name, never arrive (a monitor session subscribed to every experiment key sees them not),
#    while its answer on its own key, sent after them, does.
unauthenticated_client_refused() {
  local out rc
  out="$(timeout 120 "${compose_cmd[@]}" run --rm -T --no-deps --entrypoint env operator \
    -u GAITPREF_CHECK_ZENOH__USERNAME -u GAITPREF_CHECK_ZENOH__PASSWORD_FILE \
    gaitpref router --check --connect tcp/router:7447 --timeout-s 5 2>&1)"
  rc=$?
  printf '%s\n' "$out" | tail -n 3 >&2
  if [ $rc -ne 4 ]; then
    log "an unauthenticated session: exit $rc, not 4 (UNAVAILABLE: refused)"
    return 1
  fi
  out="$(timeout 120 "${compose_cmd[@]}" \
    run --rm -T --no-deps operator router --check --connect tcp/router:7447 --timeout-s 10 2>&1)"
  rc=$?
  if [ $rc -ne 0 ]; then
    printf '%s\n' "$out" | tail -n 5 >&2
    log "the same check as the monitor user failed (exit $rc)"
    return 1
  fi
  log "refused without credentials, accepted as monitor"
  timeout 120 "${compose_cmd[@]}" run --rm -T --no-deps --entrypoint gaitpref-env operator \
    python -c "$acl_probe" "$EXPERIMENT_ID" "$GAITPREF_OPERATOR"
}
acl_probe='
import sys, threading
from shared import keys
from shared.transport import open_session
from shared.zenoh_settings import ZenohSettings
experiment, operator = sys.argv[1], sys.argv[2]
router = ["tcp/router:7447"]
monitor = ZenohSettings(mode="client", connect=router, username="monitor",
                        password_file="/run/secrets/zenoh_monitor")
me = ZenohSettings(mode="client", connect=router, username=f"operator-{operator}",
                   password_file="/run/secrets/zenoh_operator")
denied = [keys.preference_key(experiment + "-other", operator),
          keys.preference_key(experiment, operator + "-other"),
          keys.experiment_key(experiment, keys.EXPERIMENT_PREFERENCE_LEAF)]
allowed = keys.preference_key(experiment, operator)
got, done = [], threading.Event()
def on(sample):
    got.append(str(sample.key_expr))
    if str(sample.key_expr) == allowed:
        done.set()
with open_session(monitor) as mon, open_session(me) as op:
    sub = mon.declare_subscriber(keys.EXPERIMENTS_PREFIX + "/**", on)
    threading.Event().wait(1.0)
    for key in denied:
        op.put(key, b"acl probe (denied)")
    op.put(allowed, b"acl probe (allowed)")
    arrived = done.wait(15.0)
    sub.undeclare()
leaked = [k for k in got if k in denied]
print(f"acl probe: allowed put arrived={arrived}, denied puts that arrived={leaked}", file=sys.stderr)
sys.exit(0 if arrived and not leaked else 1)
'

# ---- teardown ---------------------------------------------------------------------------------
teardown() {
  local rc=$?
  trap - EXIT INT TERM
  if [ "$stack_up" = 1 ]; then
    if [ "$rc" != 0 ] || [ "${#step_results[@]}" = 0 ] || [[ " ${step_results[*]} " == *" FAIL "* ]]; then
      log "logs of the stack (last 30 lines of each service):"
      compose logs --no-color --tail 30 >&2 || true
    fi
    log "== down -v"
    compose down -v --remove-orphans -t 10 >/dev/null 2>&1 || log "down -v failed"
  fi
  if [ "${GAITPREF_SMOKE_KEEP_IMAGES:-1}" = 0 ]; then
    docker image rm "gaitpref:$GAITPREF_IMAGE_TAG" "gaitpref-redis:$GAITPREF_IMAGE_TAG" \
      >/dev/null 2>&1 || true
  fi
  rm -f .docker-build/ca-certificates.crt
  if [ -n "$dockerd_pid" ]; then
    log "stopping the dockerd this script started (pid $dockerd_pid)"
    kill -TERM "$dockerd_pid" 2>/dev/null
    wait "$dockerd_pid" 2>/dev/null
  fi
  rm -rf "$workdir"
  printf '\n%-36s %-6s %s\n' "compose smoke step" result seconds >&2
  local i
  for i in "${!step_names[@]}"; do
    printf '%-36s %-6s %s\n' "${step_names[$i]}" "${step_results[$i]}" "${step_seconds[$i]}" >&2
  done
  if [ "$rc" = 0 ]; then log "compose smoke test passed"; else log "compose smoke test FAILED"; fi
  exit "$rc"
}
trap teardown EXIT
trap 'exit 130' INT TERM

run_all() {
  step "tools (docker, compose, debootstrap)" ensure_tools &&
  step "docker engine" ensure_dockerd &&
  step "base image" base_image &&
  step "secret files" secrets &&
  step "build images" build_images &&
  step "up (2 workers, sim profile)" stack_up &&
  step "SIGKILL a worker mid-solve" kill_worker_mid_solve &&
  step "prefer iteration 0 (client container)" prefer_0 &&
  step "prefer iteration 1 (client container)" prefer_1 &&
  step "prefer iteration 2 (client container)" prefer_2 &&
  step "experiment service finished" experiment_finished &&
  step "record: every gait solved" check_record &&
  step "killed worker's task solved elsewhere" killed_task_redone &&
  step "unauthenticated client refused" unauthenticated_client_refused
}
run_all
