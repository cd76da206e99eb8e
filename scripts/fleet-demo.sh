#!/usr/bin/env bash
# The main job: builds hint-server and hint-robot, starts the server on loopback with the shipped
# models, drives a mixed fleet through it (a right-turn-only car in a room, a Jackal with 40%
# steering and a fast drone in the city, all at once, in the first test world of each
# environment: worlds no dataset or tuning decision came from), prints per-robot results, stops
# the server. The server serves TLS with certificates made for local use and bearer tokens (one
# token for the fleet, scope plan), as a deployment would (README: a secure deployment). Extra
# arguments go to hint-robot (e.g. --episodes 5 --json --png fleet-pngs).
set -euo pipefail
cd "$(dirname "$0")/.."
echo "building hint-server and hint-robot (about 9 minutes on 2 cores from a cold cache, no burn in either; seconds when built)" >&2
cargo build --release -p hint-server -p hint-robot
target="${CARGO_TARGET_DIR:-target}/release"
port="${HINT_PORT:-50151}"
secrets="$(mktemp -d)"
"$target/hint-server" certs --out "$secrets/certs" >/dev/null
"$target/hint-server" token --name demo-fleet --tokens "$secrets/tokens.toml" \
  --token-out "$secrets/fleet.token" >/dev/null
"$target/hint-server" --listen "127.0.0.1:$port" \
  --tls-cert "$secrets/certs/server.pem" --tls-key "$secrets/certs/server-key.pem" \
  --tokens "$secrets/tokens.toml" >"${TMPDIR:-/tmp}/hint-server-demo.log" 2>&1 &
server=$!
trap 'kill -TERM $server 2>/dev/null; wait $server 2>/dev/null || true; rm -rf "$secrets"' EXIT
for _ in $(seq 100); do
  grep -q "listening on" "${TMPDIR:-/tmp}/hint-server-demo.log" 2>/dev/null && break
  kill -0 $server 2>/dev/null || { cat "${TMPDIR:-/tmp}/hint-server-demo.log"; exit 1; }
  sleep 0.1
done
grep -m1 "listening on" "${TMPDIR:-/tmp}/hint-server-demo.log" >&2
"$target/hint-robot" --server "https://localhost:$port" --ca "$secrets/certs/ca.pem" \
  --token-file "$secrets/fleet.token" \
  --fleet car-right-only:room,jackal-limited:urban,drone-fast:urban --episodes "${HINT_EPISODES:-3}" "$@"
