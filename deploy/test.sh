#!/usr/bin/env bash
# The whole test suite: sets up (venv + build, as deploy/setup.sh), then runs every test of
# the workspace in release mode (one build serves the binary and the tests). Safe to rerun.
set -euo pipefail
source "$(dirname "$0")/env.sh"
# tests/tests/multihost.rs builds network namespaces (root, iproute2) and a TLS CA (openssl).
for tool in ip openssl; do
    command -v "$tool" >/dev/null || {
        echo "error: the test suite needs '$tool' (apt-get install iproute2 openssl)" >&2
        exit 1
    }
done
[ "$(id -u)" = 0 ] || echo "warning: not root: tests/tests/multihost.rs (network namespaces) will fail" >&2
"$MCP_ROOT/deploy/setup.sh"
cd "$MCP_ROOT"
echo "==> cargo test --release --workspace"
cargo test --release --locked --workspace
