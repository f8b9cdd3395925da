"""Python side of the mcp sim-bridge: Meta-World/MuJoCo workers and dataset tools.

The Rust crate `mcp-sim-bridge` spawns `python -m mcp_sim.worker` and speaks the framed
protocol described in `crates/sim-bridge/PROTOCOL.md` over its stdin/stdout.
"""

PROTOCOL_VERSION = 1
