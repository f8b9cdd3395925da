"""Writing datasets in the project's .npz format (SPEC §4, D4RL key names)."""

from __future__ import annotations

import os

import numpy as np

FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def write(path: str, data: dict) -> None:
    """Writes a dataset atomically (tmp file + rename), with the dtypes the Rust loader reads."""
    out = {
        "observations": np.asarray(data["observations"], dtype=np.float32),
        "actions": np.asarray(data["actions"], dtype=np.float32),
        "rewards": np.asarray(data["rewards"], dtype=np.float32).reshape(-1),
        "next_observations": np.asarray(data["next_observations"], dtype=np.float32),
        "terminals": np.asarray(data["terminals"], dtype=bool).reshape(-1),
        "timeouts": np.asarray(data["timeouts"], dtype=bool).reshape(-1),
    }
    for opt, dtype in (("success", bool), ("episode_ids", np.int64)):
        if data.get(opt) is not None:
            out[opt] = np.asarray(data[opt], dtype=dtype).reshape(-1)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp.npz"
    np.savez(tmp, **out)
    os.replace(tmp, path)
