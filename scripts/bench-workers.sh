#!/usr/bin/env bash
# Episodes per minute of `pi0 eval --database` with one `pi0 worker` and then two, side by side
# on one throwaway PostgreSQL server (loopback only, removed afterwards). Each worker has one
# slot, so the second worker is the second process taking from the same queue.
#
#   scripts/bench-workers.sh [PI0_BINARY] [EPISODES_PER_TASK]
#
# Prints one line per run and a JSON summary on the last line.
set -euo pipefail
pi0="${1:-target/release/pi0}"
episodes="${2:-4}"
tasks="bussing,table_setting,grocery_bagging"

bin="$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -1)"
[ -x "$bin/initdb" ] || { echo "no PostgreSQL server (scripts/setup.sh installs it)" >&2; exit 1; }
tmp="$(mktemp -d)"
as=()
if [ "$(id -u)" -eq 0 ]; then chown postgres: "$tmp"; as=(runuser -u postgres --); fi
port="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  "${as[@]}" "$bin/pg_ctl" -D "$tmp/data" -m immediate stop >/dev/null 2>&1 || true
  rm -rf "$tmp"
}
trap cleanup EXIT
"${as[@]}" "$bin/initdb" --auth=trust --username=pi0 --no-sync -D "$tmp/data" >/dev/null
"${as[@]}" "$bin/pg_ctl" -w -D "$tmp/data" -l "$tmp/server.log" \
  -o "-c listen_addresses=127.0.0.1 -p $port -c unix_socket_directories=$tmp" start >/dev/null

summary=()
for workers in 1 2; do
  db="w$workers"
  "${as[@]}" "$bin/createdb" -h 127.0.0.1 -p "$port" -U pi0 "$db"
  url="postgres://pi0@127.0.0.1:$port/$db"
  pids=()
  for i in $(seq "$workers"); do
    RUST_LOG=warn "$pi0" worker --database "$url" --slots 1 --frame-every 0 \
      --data-dir "$tmp/worker$workers-$i" >/dev/null &
    pids+=("$!")
  done
  t0="$(date +%s.%N)"
  RUST_LOG=warn "$pi0" eval --database "$url" --tasks "$tasks" --conditions human \
    --episodes "$episodes" --policy expert --seed 1000 --out "$tmp/eval$workers" >/dev/null
  t1="$(date +%s.%N)"
  for p in "${pids[@]}"; do kill "$p"; wait "$p" 2>/dev/null || true; done
  n=$((3 * episodes))
  wall="$(python3 -c "print(f'{$t1 - $t0:.1f}')")"
  per_min="$(python3 -c "print(f'{$n * 60 / ($t1 - $t0):.2f}')")"
  echo "$workers worker(s): $n episodes in $wall s = $per_min episodes/min"
  summary+=("\"$workers\": {\"episodes\": $n, \"wall_s\": $wall, \"episodes_per_min\": $per_min}")
done
(IFS=,; echo "{${summary[*]}}")
