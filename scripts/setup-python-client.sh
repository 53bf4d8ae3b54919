#!/usr/bin/env bash
# Puts the PyPI Zenoh client (eclipse-zenoh, the same version as the Rust side) in a virtual
# environment in the project cache (.cache/venv-zenoh/), for the external-client test and for
# users who want to query the server from Python. Idempotent; prints the venv's python.
set -euo pipefail

ZENOH_VERSION=1.10.2
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="${MVSA_CACHE_DIR:-$root/.cache}/venv-zenoh"

if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c "import zenoh, importlib.metadata as m, sys; sys.exit(m.version('eclipse-zenoh') != '${ZENOH_VERSION}')" 2>/dev/null; then
  echo "$venv/bin/python"
  exit 0
fi

python=$(command -v python3 || command -v python || true)
if [ -z "$python" ]; then
  echo "error: python3 is needed for the Python Zenoh client" >&2
  exit 1
fi
rm -rf "$venv"
"$python" -m venv "$venv" >&2
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "eclipse-zenoh==${ZENOH_VERSION}" >&2
"$venv/bin/python" -c "import zenoh, importlib.metadata as m; print('eclipse-zenoh', m.version('eclipse-zenoh'))" >&2
echo "$venv/bin/python"
