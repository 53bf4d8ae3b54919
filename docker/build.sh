#!/usr/bin/env bash
# Builds MVSA's container images from the workspace, FROM scratch (no image registry is
# reachable): the binaries of the test profile (target/debug), a real zenohd 1.10.2 router built
# from crates.io, the shared libraries ldd lists for them, and ONNX Runtime's library.
#
#   bash docker/build.sh
#
# Images: mvsa/router:local, mvsa/edge-agent:local, mvsa/fusion-server:local.
# Environment:
#   ZENOHD            a zenohd 1.10.2 to use instead of looking on PATH and in $CARGO_HOME/bin
#   MVSA_MODELS_DIR   the model directories baked into the fusion server (default: models/)
#   MVSA_CACHE_DIR    the project cache (default: .cache/), as scripts/setup-ort.sh
#   MVSA_SKIP_CARGO=1 use the binaries already in target/debug instead of running cargo build
set -euo pipefail

ZENOHD_VERSION=1.10.2
ORT_LIB=libonnxruntime.so.1.31.1
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache="${MVSA_CACHE_DIR:-$root/.cache}"
cargo_home="${CARGO_HOME:-$HOME/.cargo}"
models="${MVSA_MODELS_DIR:-$root/models}"
context="$root/target/docker-context"

images=(router edge-agent fusion-server)
if [ $# -gt 0 ]; then
  echo "usage: bash docker/build.sh   (builds ${images[*]}; see the environment above)" >&2
  exit 2
fi

step() { printf '\n== %s\n' "$*"; }
started=$SECONDS

if ! docker info >/dev/null 2>&1; then
  echo "error: no docker engine answers (docker info failed); start dockerd first" >&2
  exit 1
fi

# A zenohd prints e.g. "zenohd v1.10.2 built with rustc ..." for --version.
is_zenohd() {
  local out
  [ -x "$1" ] && out=$("$1" --version 2>&1) && [[ "$out" == *"zenohd v${ZENOHD_VERSION} "* ]]
}
find_zenohd() {
  local c
  for c in "${ZENOHD:-}" "$(command -v zenohd || true)" "$cargo_home/bin/zenohd"; do
    if [ -n "$c" ] && is_zenohd "$c"; then
      echo "$c"
      return 0
    fi
  done
  return 1
}

step "zenohd ${ZENOHD_VERSION}"
if ! zenohd=$(find_zenohd); then
  # Built once per machine into $CARGO_HOME/bin (about 10 minutes on 2 cores), where later
  # runs find it; its build dir survives an interrupted build and is removed after success.
  echo "building zenohd ${ZENOHD_VERSION} from crates.io (cargo install; once per machine) ..."
  cargo install zenohd --version "$ZENOHD_VERSION" --locked --root "$cargo_home" \
    --target-dir "$cache/zenohd-build"
  rm -rf "$cache/zenohd-build"
  zenohd=$(find_zenohd) || {
    echo "error: cargo install produced no working zenohd ${ZENOHD_VERSION}: $cargo_home/bin/zenohd" >&2
    exit 1
  }
fi
echo "zenohd ${ZENOHD_VERSION}: $zenohd"

step "binaries (cargo build, dev profile: target/debug)"
if [ "${MVSA_SKIP_CARGO:-0}" = 1 ]; then
  echo "MVSA_SKIP_CARGO=1: using the binaries already in target/debug"
else
  # The whole workspace with every target, as the test run builds it: the same feature
  # unification (dev-dependencies included), so neither build makes the other recompile, and
  # after `cargo nextest run --workspace` this is a no-op.
  cargo build --locked --workspace --all-targets
fi
bins=(mvsa edge-agent fusion-server)
for bin in "${bins[@]}"; do
  [ -x "target/debug/$bin" ] || {
    echo "error: cargo built no $bin binary: $root/target/debug/$bin" >&2
    exit 1
  }
done

step "onnx runtime and models"
bash scripts/setup-ort.sh
if ! compgen -G "$models/*/manifest.json" >/dev/null; then
  echo "error: no trained model directory (DIR/<domain>/manifest.json) to bake into the fusion server; train one (trainer/README.md) or set MVSA_MODELS_DIR: $models" >&2
  exit 1
fi

step "build context: $context"
rm -rf "$context"
mkdir -p "$context/rootfs/tmp" "$context/rootfs/data" "$context/bin" "$context/ort" "$context/models"
elves=()
for bin in "${bins[@]}"; do
  cp "target/debug/$bin" "$context/bin/$bin"
  elves+=("$context/bin/$bin")
done
cp "$zenohd" "$context/bin/zenohd"
elves+=("$context/bin/zenohd")
cp "$cache/onnxruntime/$ORT_LIB" "$context/ort/$ORT_LIB"
elves+=("$context/ort/$ORT_LIB")
for manifest in "$models"/*/manifest.json; do
  cp -r "$(dirname "$manifest")" "$context/models/"
  echo "model: $(dirname "$manifest")"
done
# Every library ldd resolves, and the dynamic loader, copied (symlinks followed) to the path ldd
# names, which is where the loader and the binaries' interpreter field look for them.
for elf in "${elves[@]}"; do
  deps=$(ldd "$elf")
  if [[ "$deps" == *"not found"* ]]; then
    echo "error: a shared library of $elf is missing on this machine:" >&2
    grep 'not found' <<<"$deps" >&2
    exit 1
  fi
  grep -oE '/[^ ]+' <<<"$deps" || true
done | sort -u | while read -r lib; do
  [ -e "$lib" ] || continue
  mkdir -p "$context/rootfs$(dirname "$lib")"
  cp -L "$lib" "$context/rootfs$lib"
done
du -sh "$context"/* | sed 's|'"$context"'/||'

for image in "${images[@]}"; do
  step "image mvsa/$image:local"
  # The legacy builder: BuildKit needs buildx, which this machine's docker client may lack.
  DOCKER_BUILDKIT=0 docker build --quiet --target "$image" -t "mvsa/$image:local" \
    -f "$root/docker/Dockerfile" "$context"
done
docker images --filter 'reference=mvsa/*:local' --format '{{.Repository}}:{{.Tag}}  {{.Size}}'
echo "built ${images[*]} in $((SECONDS - started)) s"
