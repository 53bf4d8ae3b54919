#!/usr/bin/env bash
# The main job end to end on the embedded default (simulated onion sorting, three cameras):
# installs ONNX Runtime if needed, builds, and runs `mvsa demo`. Extra arguments go to it.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/setup-ort.sh
# Exactly the test suite's build (dev profile, every workspace target): features unify the same
# way, so running the demo and then the tests never compiles anything twice. (`cargo run -p
# mvsa-cli` would resolve features for that one package and rebuild most dependencies.)
cargo build --locked --workspace --all-targets
exec "${CARGO_TARGET_DIR:-target}/debug/mvsa" demo "$@"
