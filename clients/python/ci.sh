#!/usr/bin/env bash
# Builds `cybo`, installs this package (stubs generated from proto/ by
# grpcio-tools at build time) with pytest and the `rerun` extra (rerun-sdk,
# for the episode export to .rrd) into a venv, and runs the tests against a
# real `cybo up`. CYBO_REQUIRE_RERUN=1: the Rerun export tests fail instead of
# skipping if rerun-sdk is missing. Usage: bash clients/python/ci.sh
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
target="${CARGO_TARGET_DIR:-$repo/target}"
venv="${CYBO_PY_VENV:-$target/py-venv}"
(cd "$repo" && cargo build -p cybo-cli --locked --quiet)
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --upgrade pip
"$venv/bin/pip" install --quiet "$here[test,rerun]"
cd "$here"
CYBO_REQUIRE_RERUN=1 CYBO_BIN="$target/debug/cybo" "$venv/bin/python" -m pytest -q tests
