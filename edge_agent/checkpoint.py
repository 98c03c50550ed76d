"""Edge checkpoints: the SNN's state and the plant's, written atomically.

A checkpoint holds everything an edge needs to resume: the SNN's ``state_dict`` (learned slow
weights, filtered rates ``r`` -- which carry the current output ``u_hat = D r`` -- membrane,
counters, and the fixed D, M, theta), the plant state, the step and the last reference seq.
It is written to a temporary file in the same folder, fsynced, then renamed over the old one, so
a crash at any moment leaves either the old or the new checkpoint, never a torn file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from edge_agent.agent import EdgeCore

_PREFIX = "snn."


def save_checkpoint(path: str | Path, core: EdgeCore, step: int, last_ref_seq: int) -> None:
    """Write ``core``'s state at ``step`` to ``path`` atomically."""
    path = Path(path)
    arrays: dict[str, Any] = {_PREFIX + k: np.asarray(v) for k, v in core.snn.state_dict().items()}
    arrays.update(p=core.p, v=core.v, step=np.int64(step), last_ref_seq=np.int64(last_ref_seq),
                  uav=np.int64(core.uav_id))
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: str | Path, core: EdgeCore, keep_velocity: bool = False) -> dict[str, int]:
    """Restore ``core`` from ``path``; returns ``{"step", "last_ref_seq"}``.

    The plant resumes at the checkpointed position; unless ``keep_velocity`` it is hovering
    (v = 0), like an autopilot holding position while its companion computer restarted."""
    with np.load(path) as data:
        if int(data["uav"]) != core.uav_id:
            raise ValueError(f"{path}: checkpoint of UAV {int(data['uav'])}, not {core.uav_id}")
        state = {k[len(_PREFIX):]: _scalar(data[k]) for k in data.files if k.startswith(_PREFIX)}
        core.snn.load_state_dict(state)
        core.p = np.array(data["p"], dtype=float)
        core.v = np.array(data["v"], dtype=float) if keep_velocity else np.zeros(3)
        return {"step": int(data["step"]), "last_ref_seq": int(data["last_ref_seq"])}


def save_plant(path: str | Path, core: EdgeCore) -> None:
    """Write the plant's state (p, v) next to the checkpoint, every batch, atomically (no fsync).

    This stands for the physical UAV, which outlives its flight computer: a restarted edge
    resumes the SNN from the last checkpoint but the plant from where the UAV physically is."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        np.save(fh, np.concatenate([core.p, core.v]), allow_pickle=False)
    os.replace(tmp, path)


def load_plant(path: str | Path, core: EdgeCore) -> bool:
    """Restore the plant position from ``save_plant``'s file, hovering (v = 0); False if none."""
    path = Path(path)
    if not path.exists():
        return False
    state = np.load(path, allow_pickle=False)
    core.p = np.array(state[:3], dtype=float)
    core.v = np.zeros(3)
    return True


def _scalar(a: np.ndarray) -> Any:
    return a.item() if a.ndim == 0 else np.array(a)
