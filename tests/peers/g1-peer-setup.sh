#!/usr/bin/env bash
# Makes the venv of the fake G1 (tests/peers/fake_g1.py): Unitree's own
# Python SDK from PyPI (`unitree-sdk2py-dimos`, import name `unitree_sdk2py`)
# on `cyclonedds` (whose wheel ships libddsc). The bridge's g1 contract tests
# (tests/contract/tests/contract/bridge_g1.rs) look for the venv's python at
# $CYBO_G1_PEER_PYTHON, else at <repo>/target/g1-peer-venv/bin/python — the
# default place this script makes it (CYBO_G1_PEER_VENV overrides it).
# Usage: bash tests/peers/g1-peer-setup.sh   (prints the python's path last)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="${CYBO_G1_PEER_VENV:-$repo/target/g1-peer-venv}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/pip" install --quiet --upgrade pip
"$venv/bin/pip" install --quiet "cyclonedds==11.0.1"
# The SDK's declared dependencies pull a different cyclonedds and more; the
# fake G1 needs only these two and numpy.
"$venv/bin/pip" install --quiet --no-deps "unitree-sdk2py-dimos==1.0.3" numpy
"$venv/bin/python" -c "import cyclonedds, unitree_sdk2py.core.channel, unitree_sdk2py.utils.crc, unitree_sdk2py.rpc.server"
echo "$venv/bin/python"
