#!/usr/bin/env bash
# The whole test suite: sets up (venv + build, as deploy/setup.sh), then runs every test of
# the workspace in release mode (one build serves the binary and the tests). Safe to rerun.
set -euo pipefail
source "$(dirname "$0")/env.sh"
"$MCP_ROOT/deploy/setup.sh"
cd "$MCP_ROOT"
echo "==> cargo test --release --workspace"
cargo test --release --locked --workspace
