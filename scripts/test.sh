#!/usr/bin/env bash
# The whole MVSA test suite on a fresh machine: installs what it needs (ONNX Runtime and the
# Python Zenoh client from PyPI), then checks formatting, the wire crate's dependency boundary
# and lints, and runs every test.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"

step() { printf '\n== %s\n' "$*"; }

step "setup: onnx runtime"
bash scripts/setup-ort.sh

step "setup: librealsense2 (the RealSense binding's library tests; no camera needed)"
bash scripts/setup-realsense.sh
export MVSA_REQUIRE_REALSENSE=1

step "setup: python zenoh client (the external-client test)"
MVSA_PYTHON=$(bash scripts/setup-python-client.sh | tail -n 1)
export MVSA_PYTHON
# The suite installed it, so the test must not skip.
export MVSA_REQUIRE_PYTHON_CLIENT=1

step "format"
cargo fmt --all --check

step "proto has no async, zenoh or onnx runtime dependency"
tree=$(cargo tree --locked -p mvsa-proto -e normal,build --prefix none)
forbidden=$(grep -E '^(tokio|zenoh|ort|ort-sys|async-std|mio) ' <<<"$tree" || true)
if [ -n "$forbidden" ]; then
  echo "error: mvsa-proto must stay free of these dependencies:"
  echo "$forbidden"
  exit 1
fi
echo "ok"

step "clippy"
cargo clippy --locked --workspace --all-targets -- -D warnings

step "tests"
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --locked --workspace --no-fail-fast
else
  echo "(cargo-nextest not installed: using cargo test)"
  cargo test --locked --workspace --no-fail-fast
fi

step "docker harness (skipped without a Docker engine)"
bash docker/harness.sh
