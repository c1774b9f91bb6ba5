#!/usr/bin/env bash
# Runs the SAM3 server's tests (fake processor; no weights, no GPU).
# Uses the current python3 when it has grpcio, grpcio-tools, numpy and pytest;
# otherwise a virtual environment under $SAM3_TEST_VENV (default
# ~/.cache/cybo-waiter/sam3-test-venv), created on first use.
set -euo pipefail
cd "$(dirname "$0")"
py="${PYTHON:-python3}"
if ! "$py" -c "import grpc, grpc_tools, numpy, pytest" 2>/dev/null; then
  venv="${SAM3_TEST_VENV:-$HOME/.cache/cybo-waiter/sam3-test-venv}"
  if [ ! -x "$venv/bin/python" ]; then
    "$py" -m venv "$venv"
    "$venv/bin/pip" install --quiet "grpcio>=1.60" "grpcio-tools>=1.60" "protobuf>=4.25" "numpy>=1.24" "pytest>=7"
  fi
  py="$venv/bin/python"
fi
exec "$py" -m pytest -q -p no:cacheprovider tests "$@"
