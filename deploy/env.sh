# Sourced by the deploy scripts: where things live.
MCP_ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# Builds are slow on 2 cores: keep one target directory outside the clone so that fresh
# clones (CI) reuse compiled dependencies. Override with CARGO_TARGET_DIR.
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/mcp/target}
export MCP_PYTHON=${MCP_PYTHON:-$MCP_ROOT/.venv/bin/python}
# MCP_BIN may name another build (e.g. a frozen copy for a long sweep while you rebuild).
MCP_BIN=${MCP_BIN:-$CARGO_TARGET_DIR/release/mcp}
