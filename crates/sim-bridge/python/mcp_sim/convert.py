"""Importers into the project's dataset format.

- ``lire``: a LiRE replay-buffer pickle: a dict of arrays ``observations, actions,
  next_observations, rewards, dones`` (optionally ``success``), episodes of ``--episode-len``
  steps. ``dones`` marks episode ends; Meta-World episodes end by time limit, so they become
  timeouts. Without ``dones`` the episode length decides.
- ``d4rl``: a D4RL/Minari-style HDF5 file with ``observations, actions, rewards, terminals,
  timeouts`` and optionally ``next_observations`` and ``infos/success`` (or ``success``).
  Without ``next_observations`` they are derived within episodes, dropping each episode's
  last transition (its successor is unknown).

Prints JSON lines (``note`` events, then ``done``); the Rust side validates the result.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys

import numpy as np

from . import datasets


def emit(event):
    print(json.dumps(event), flush=True)


def fail(message):
    emit({"event": "error", "message": message})
    return 2


def episode_ends(n: int, episode_len: int) -> np.ndarray:
    ends = np.zeros(n, bool)
    ends[episode_len - 1 :: episode_len] = True
    return ends


def from_lire(path: str, episode_len: int):
    with open(path, "rb") as f:
        raw = pickle.load(f)
    if not isinstance(raw, dict):
        raise ValueError(f"expected a dict of arrays, found {type(raw).__name__}")
    missing = [k for k in ("observations", "actions", "next_observations", "rewards") if k not in raw]
    if missing:
        raise ValueError(f"missing keys {missing}; found {sorted(raw)}")
    n = len(raw["observations"])
    if "dones" in raw:
        timeouts = np.asarray(raw["dones"]).reshape(-1).astype(bool)
    else:
        emit({"event": "note", "message": f"no `dones`: episodes of {episode_len} steps assumed"})
        timeouts = episode_ends(n, episode_len)
    return {
        "observations": raw["observations"],
        "actions": raw["actions"],
        "next_observations": raw["next_observations"],
        "rewards": raw["rewards"],
        "terminals": np.zeros(n, bool),
        "timeouts": timeouts,
        "success": raw.get("success"),
    }


def from_d4rl(path: str, episode_len: int):
    import h5py

    with h5py.File(path, "r") as f:
        keys = set(f.keys())
        missing = [k for k in ("observations", "actions", "rewards") if k not in keys]
        if missing:
            raise ValueError(f"missing datasets {missing}; found {sorted(keys)}")
        obs = f["observations"][()]
        n = len(obs)
        terminals = f["terminals"][()].astype(bool) if "terminals" in keys else np.zeros(n, bool)
        if "timeouts" in keys:
            timeouts = f["timeouts"][()].astype(bool)
        else:
            emit({"event": "note", "message": f"no `timeouts`: episodes of {episode_len} steps assumed"})
            timeouts = episode_ends(n, episode_len) & ~terminals
        success = None
        if "success" in keys:
            success = f["success"][()]
        elif "infos" in keys and "success" in f["infos"]:
            success = f["infos/success"][()]
        data = {
            "observations": obs,
            "actions": f["actions"][()],
            "rewards": f["rewards"][()],
            "terminals": terminals,
            "timeouts": timeouts,
            "success": success,
        }
        if "next_observations" in keys:
            data["next_observations"] = f["next_observations"][()]
            return data
    # Derive successors inside episodes; the last step of each episode has none.
    ends = terminals | timeouts
    keep = np.ones(n, bool)
    nxt = np.empty_like(obs)
    nxt[:-1] = obs[1:]
    last = np.flatnonzero(ends)
    start = 0
    for e in list(last) + ([n - 1] if n and not ends[-1] else []):
        if terminals[e]:
            nxt[e] = obs[e]  # terminal: the successor is never bootstrapped from
        else:
            keep[e] = False
            if e - 1 >= start:
                timeouts[e - 1] = True
        start = e + 1
    emit({"event": "note", "message": f"no `next_observations`: derived, dropping {int((~keep).sum())} episode-final transitions"})
    out = {k: (None if v is None else np.asarray(v)[keep]) for k, v in data.items()}
    out["next_observations"] = nxt[keep]
    out["timeouts"] = timeouts[keep]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mcp_sim.convert")
    ap.add_argument("--format", choices=["lire", "d4rl"], required=True)
    ap.add_argument("--input", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--episode-len", type=int, default=500)
    args = ap.parse_args(argv)
    try:
        data = (from_lire if args.format == "lire" else from_d4rl)(args.input, args.episode_len)
        datasets.write(args.out, data)
    except (OSError, ValueError, KeyError, pickle.UnpicklingError) as e:
        return fail(f"{args.input}: {e}")
    emit({"event": "done", "path": args.out})
    return 0


if __name__ == "__main__":
    sys.exit(main())
