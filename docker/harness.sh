#!/usr/bin/env bash
# The docker-compose fault harness: builds the images (docker/build.sh), brings up the router,
# three camera hosts and the fusion server, waits until trajectories flow, then kills, cuts off
# and freezes camera hosts and restarts the fusion server and the router, checking from the host
# (a Zenoh client session through the router's published port) that each fault is detected, recovered from by itself and loses no step
# already served. Prints a table; exits 1 on any failure.
#
#   bash docker/harness.sh [--no-build] [--keep] [--port N]
#
# Without a Docker engine (docker info fails) it says it skipped and exits 0, so CI may always
# call it.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"

build=1
args=()
for arg in "$@"; do
  case "$arg" in
    --no-build) build=0 ;;
    *) args+=("$arg") ;;
  esac
done

if ! command -v docker >/dev/null 2>&1 || ! docker info >/dev/null 2>&1; then
  echo "docker harness: SKIPPED: no Docker engine answers here (docker info failed)"
  exit 0
fi
if docker compose version >/dev/null 2>&1; then
  compose="docker compose"
elif command -v docker-compose >/dev/null 2>&1; then
  compose="docker-compose"
else
  echo "error: the Docker engine answers but neither 'docker compose' nor 'docker-compose' exists; install docker-compose" >&2
  exit 1
fi

started=$SECONDS
if [ "$build" = 1 ]; then
  bash docker/build.sh
fi
echo "docker harness: images ready after $((SECONDS - started)) s; compose: $compose"
# The checks are a Rust binary of the test profile (tests/src/bin/mvsa-docker-harness.rs), built
# by the same `cargo build --workspace --all-targets` as everything else.
harness="${CARGO_TARGET_DIR:-target}/debug/mvsa-docker-harness"
if [ ! -x "$harness" ]; then
  cargo build --locked --workspace --all-targets
fi
"$harness" --compose "$compose" "${args[@]}"
