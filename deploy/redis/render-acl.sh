#!/bin/sh
# render-acl.sh TEMPLATE SECRETS_DIR OUT: the aclfile of TEMPLATE (deploy/redis/users.acl) with
# each PASSWORD(<role>) replaced by #<SHA-256 of SECRETS_DIR/redis_<role>, trailing newline
# stripped> and the comments dropped, written to OUT (mode 0600). Passwords never reach argv.
set -eu
template="$1" secrets="$2" out="$3"
umask 077
tmp="$out.tmp"
grep -v '^[[:space:]]*\(#\|$\)' "$template" >"$tmp"
for role in $(sed -n 's/.*PASSWORD(\([a-z0-9_-]*\)).*/\1/p' "$tmp"); do
  file="$secrets/redis_$role"
  if [ ! -s "$file" ]; then
    echo "gaitpref-redis: no password for the Redis user '$role' in $file" \
      "(mount the redis_$role secret there)" >&2
    rm -f "$tmp"
    exit 78
  fi
  hash="$(printf '%s' "$(cat "$file")" | sha256sum | cut -d' ' -f1)"
  sed -i "s/PASSWORD($role)/#$hash/" "$tmp"
done
mv "$tmp" "$out"
