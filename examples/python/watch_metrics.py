#!/usr/bin/env python3
"""Print the live metrics of mcp runs from Python, with the `eclipse-zenoh` package.

    .venv/bin/python examples/python/watch_metrics.py --router tcp/127.0.0.1:7447 [--run RUN]

Every mcp node is a zenoh client of one router, so this script is one too. Training metrics
(`mcp/v4/run/<run>/metrics`) and evaluation results (`mcp/v4/run/<run>/eval/<step>`) are
JSON objects with `schema` and `kind` fields (crates/proto); snapshots are bincode and not
meant for Python. eclipse-zenoh is pinned to the Rust side's version (1.10.2) in
crates/sim-bridge/python/requirements.txt.
"""

import argparse
import json
import queue
import sys

import zenoh

SCHEMA = 4


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--router", default="tcp/127.0.0.1:7447")
    p.add_argument("--run", default="*", help="one run id, or * for every run")
    p.add_argument("--count", type=int, default=0, help="exit after this many messages (0: never)")
    p.add_argument("--timeout", type=float, default=0.0, help="exit with status 1 after this many seconds of silence (0: never)")
    args = p.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.router]))
    conf.insert_json5("scouting/multicast/enabled", "false")

    inbox: "queue.Queue[tuple[str, bytes]]" = queue.Queue()

    def on_sample(sample: "zenoh.Sample") -> None:
        inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

    with zenoh.open(conf) as session:
        subs = [
            session.declare_subscriber(f"mcp/v{SCHEMA}/run/{args.run}/metrics", on_sample),
            session.declare_subscriber(f"mcp/v{SCHEMA}/run/{args.run}/eval/*", on_sample),
        ]
        print(f"listening on {args.router} for run {args.run}", flush=True)
        seen = 0
        while args.count == 0 or seen < args.count:
            try:
                key, payload = inbox.get(timeout=args.timeout or None)
            except queue.Empty:
                print("no messages", file=sys.stderr)
                return 1
            try:
                msg = json.loads(payload)
            except ValueError:
                print(f"skipping a non-JSON message on {key}", file=sys.stderr)
                continue
            if not isinstance(msg, dict) or msg.get("schema") != SCHEMA:
                print(f"skipping a message of another schema on {key}", file=sys.stderr)
                continue
            seen += 1
            if msg.get("kind") == "training_metrics":
                vals = "  ".join(f"{k} {v:.4g}" for k, v in sorted(msg["values"].items())[:4])
                print(
                    f"{msg['run_id']} {msg['phase']} step {msg['step']}/{msg['total_steps']} "
                    f"{msg['steps_per_s']:.1f} steps/s  {vals}",
                    flush=True,
                )
            elif msg.get("kind") == "eval_result":
                print(
                    f"{msg['run_id']} eval step {msg['step']}: success {100 * msg['success_rate']:.1f} % "
                    f"deterministic, {100 * msg['stochastic_success_rate']:.1f} % stochastic "
                    f"over {msg['episodes']} episodes (by {msg['evaluator_id']})",
                    flush=True,
                )
        del subs
    return 0


if __name__ == "__main__":
    sys.exit(main())
