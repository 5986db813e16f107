#!/usr/bin/env bash
# apt-install.sh PACKAGE[:COMMAND] ...: install the Debian packages the scripts need on a fresh
# machine (a library has no command). A PACKAGE:COMMAND is skipped when COMMAND is on PATH
# already, a bare PACKAGE when dpkg has it installed. One `apt-get update` (a fresh machine has
# no package lists), non-interactive, without recommends; as root, else through sudo. Prints
# nothing when nothing is missing.
set -euo pipefail
missing=()
for spec in "$@"; do
  pkg="${spec%%:*}"
  cmd="${spec#*:}"
  if [ "$cmd" = "$spec" ]; then
    status="$(dpkg-query -W -f='${db:Status-Status}' "$pkg" 2>/dev/null)" || status=""
    [ "$status" = installed ] || missing+=("$pkg")
  elif ! command -v "$cmd" >/dev/null 2>&1; then
    missing+=("$pkg")
  fi
done
[ ${#missing[@]} -gt 0 ] || exit 0
if ! command -v apt-get >/dev/null 2>&1; then
  echo "apt-install.sh: no apt-get here: install ${missing[*]} (Debian package names)" >&2
  exit 1
fi
echo "installing ${missing[*]} with apt-get" >&2
if [ "$(id -u)" = 0 ]; then
  as_root=()
elif command -v sudo >/dev/null 2>&1; then
  as_root=(sudo)
else
  echo "apt-install.sh: not root and no sudo: install ${missing[*]} (apt-get install)" >&2
  exit 1
fi
"${as_root[@]}" apt-get update -qq
"${as_root[@]}" env DEBIAN_FRONTEND=noninteractive \
  apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
