#!/usr/bin/env bash
# Puts ONNX Runtime's shared library in the project cache (.cache/onnxruntime/), taken from the
# `onnxruntime` wheel on PyPI, the one place these machines can get it from. Idempotent.
set -euo pipefail

ORT_VERSION=1.31.1
LIB="libonnxruntime.so.${ORT_VERSION}"
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
dest="${MVSA_CACHE_DIR:-$root/.cache}/onnxruntime"

if [ -f "$dest/$LIB" ]; then
  echo "onnx runtime ${ORT_VERSION}: $dest/$LIB"
  exit 0
fi

python=$(command -v python3 || command -v python || true)
if [ -z "$python" ]; then
  echo "error: python3 with pip is needed to fetch the onnxruntime wheel from PyPI" >&2
  exit 1
fi

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
echo "fetching onnxruntime==${ORT_VERSION} from PyPI ..."
"$python" -m pip download --quiet --no-deps --only-binary=:all: --dest "$tmp" "onnxruntime==${ORT_VERSION}"
mkdir -p "$dest"
"$python" - "$tmp" "$dest" "$LIB" <<'PY'
import glob, os, sys, zipfile
tmp, dest, lib = sys.argv[1:]
wheels = glob.glob(os.path.join(tmp, "onnxruntime-*.whl"))
if not wheels:
    sys.exit("error: pip fetched no onnxruntime wheel")
member = "onnxruntime/capi/" + lib
with zipfile.ZipFile(wheels[0]) as zf:
    try:
        data = zf.read(member)
    except KeyError:
        sys.exit(f"error: {member} is not in {os.path.basename(wheels[0])}")
part = os.path.join(dest, lib + ".part")
with open(part, "wb") as f:
    f.write(data)
os.replace(part, os.path.join(dest, lib))
PY
echo "onnx runtime ${ORT_VERSION}: $dest/$LIB"
