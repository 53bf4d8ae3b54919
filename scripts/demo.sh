#!/usr/bin/env bash
# The main job end to end on the embedded default (simulated onion sorting, three cameras):
# installs ONNX Runtime if needed, builds, and runs `mvsa demo`. Extra arguments go to it.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/setup-ort.sh
# The dev profile is the one the tests use, so running both never builds the world twice.
cargo run --locked -q -p mvsa-cli --bin mvsa -- demo "$@"
