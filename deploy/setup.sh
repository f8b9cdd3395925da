#!/usr/bin/env bash
# Sets up everything the project needs; safe to run again (it only redoes what changed):
#   1. .venv with the pinned Python packages of crates/sim-bridge/python/requirements.txt
#   2. a release build of the `mcp` binary (none when MCP_BIN names another binary)
set -euo pipefail
source "$(dirname "$0")/env.sh"
cd "$MCP_ROOT"

PY=${PYTHON:-python3}
if ! command -v "$PY" >/dev/null 2>&1; then
    echo "error: Python 3.10 or newer is required, and '$PY' was not found." >&2
    echo "       Install it (e.g. apt-get install python3 python3-venv) or set PYTHON=/path/to/python3." >&2
    exit 1
fi
if ! "$PY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)'; then
    echo "error: Python 3.10 or newer is required; $PY is $("$PY" --version 2>&1)." >&2
    echo "       Set PYTHON=/path/to/python3.10+ and run again." >&2
    exit 1
fi

if [ ! -x .venv/bin/python ]; then
    echo "==> creating .venv with $("$PY" --version)"
    if ! "$PY" -m venv .venv; then
        echo "error: '$PY -m venv' failed; on Debian/Ubuntu install python3-venv." >&2
        exit 1
    fi
fi

REQ=crates/sim-bridge/python/requirements.txt
STAMP=.venv/.mcp-requirements.sha256
want=$(sha256sum "$REQ" | cut -d' ' -f1)
if [ "$(cat "$STAMP" 2>/dev/null || true)" != "$want" ]; then
    echo "==> installing pinned Python packages ($REQ)"
    .venv/bin/python -m pip install --quiet --disable-pip-version-check -r "$REQ"
    .venv/bin/python -c 'import metaworld, mujoco, gymnasium, h5py, packaging, numpy, zenoh'
    echo "$want" > "$STAMP"
fi
# Make `python -m mcp_sim.*` importable from the venv wherever it runs.
site=$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "$MCP_ROOT/crates/sim-bridge/python" > "$site/mcp_sim.pth"

if [ "$MCP_BIN" != "$CARGO_TARGET_DIR/release/mcp" ]; then
    # A frozen copy (a long sweep's): run it as it is, and do not build the working tree,
    # which may be half-edited while the sweep runs.
    [ -x "$MCP_BIN" ] || { echo "error: MCP_BIN=$MCP_BIN is not an executable" >&2; exit 1; }
    echo "==> setup done: using MCP_BIN=$MCP_BIN as it is (no build)"
    exit 0
fi
echo "==> building mcp (release) into $CARGO_TARGET_DIR"
cargo build --release --locked -p mcp-cli
echo "==> setup done: $MCP_BIN"
