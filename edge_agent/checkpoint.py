"""Edge checkpoints: the SNN's state and the plant's, written atomically.

A checkpoint holds everything an edge needs to resume: the SNN's ``state_dict`` (learned slow
weights, filtered rates ``r`` -- which carry the current output ``u_hat = D r`` -- membrane,
counters, and the fixed D, M, theta), the plant state, the step and the last reference seq.
It is written to a temporary file in the same folder, fsynced, then renamed over the old one, so
a crash at any moment leaves either the old or the new checkpoint, never a torn file.

`CheckpointWriter` does the writing on a background thread: the edge takes a snapshot (copies of
a few small arrays) and flies on instead of waiting for the write and ``fsync`` (~1.5 ms of CPU a
checkpoint, up to tens of ms of wall time when all of a fleet's edges checkpoint at the same step).
Measured on flock6, the cost is mostly CPU, not the wait: checkpoints off saved ~0.8 s of stepping,
the background thread alone nothing measurable; what helped was checkpointing less often
(`edge_agent.service.CHECKPOINT_EVERY`).
"""

from __future__ import annotations

import logging
import mmap
import threading
from pathlib import Path
from typing import Any

import numpy as np

from common.files import write_atomic
from edge_agent.agent import EdgeCore

_PREFIX = "snn."
_PLANT_BYTES = 6 * 8  # the plant file: p and v, little-endian float64


log = logging.getLogger("neurotwin.edge")


def snapshot(core: EdgeCore, step: int, last_ref_seq: int) -> dict[str, np.ndarray]:
    """Copies of everything a checkpoint of ``core`` at ``step`` holds (safe to write later)."""
    arrays: dict[str, Any] = {_PREFIX + k: np.array(v, copy=True) for k, v in core.snn.state_dict().items()}
    arrays.update(p=np.array(core.p, copy=True), v=np.array(core.v, copy=True), step=np.int64(step),
                  last_ref_seq=np.int64(last_ref_seq), uav=np.int64(core.uav_id))
    return arrays


def write_snapshot(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write a `snapshot` to ``path`` atomically."""
    write_atomic(Path(path), lambda fh: np.savez(fh, **arrays))


class CheckpointWriter:
    """Writes snapshots to one path on a background thread; the newest waiting snapshot wins (an
    older one not yet written is skipped). `close` writes what is still waiting."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._cond = threading.Condition()
        self._waiting: dict[str, np.ndarray] | None = None
        self._closed = False
        self._writing = False
        self.written = 0
        self._thread = threading.Thread(target=self._run, name=f"checkpoint-{self.path.stem}", daemon=True)
        self._thread.start()

    def submit(self, arrays: dict[str, np.ndarray]) -> None:
        with self._cond:
            self._waiting = arrays
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._waiting is None and not self._closed:
                    self._cond.wait()
                arrays, self._waiting = self._waiting, None
                if arrays is None:
                    return
                self._writing = True
            try:
                write_snapshot(self.path, arrays)
                self.written += 1
            except OSError as e:  # a full disk must not stop the UAV: log, keep the older checkpoint
                log.error("checkpoint %s not written: %s", self.path, e)
            finally:
                with self._cond:
                    self._writing = False
                    self._cond.notify_all()

    def flush(self, timeout_s: float = 10.0) -> None:
        """Wait until every submitted snapshot is written (or skipped for a newer one)."""
        with self._cond:
            self._cond.wait_for(lambda: (self._waiting is None and not self._writing) or not self._thread.is_alive(),
                                timeout_s)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write the waiting snapshot, if any, and stop the thread."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout_s)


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


class PlantFile:
    """The plant's state (p, v) next to the checkpoint, updated every batch in a memory-mapped file.

    It stands for the physical UAV, which outlives its flight computer: a restarted edge resumes
    the SNN from the last checkpoint but the plant from where the UAV physically is. An in-place
    write of 6 floats to a mapped page costs about a microsecond (a file rewrite per batch cost
    ~180 us); a process crash cannot tear it (the page is in the kernel's cache). The mapping is
    viewed as a plain ndarray (`np.memmap`'s subclass costs Python calls on every slice)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._state: np.ndarray | None = None  # (6,) <f8 view of the mapping (it keeps the map open): p then v

    def save(self, core: EdgeCore) -> None:
        state = self._state
        if state is None:
            with open(self.path, "r+b" if self.path.exists() else "w+b") as fh:
                fh.truncate(_PLANT_BYTES)
                state = self._state = np.ndarray((6,), "<f8", mmap.mmap(fh.fileno(), _PLANT_BYTES))
        state[:3] = core.p
        state[3:] = core.v

    def load(self, core: EdgeCore) -> bool:
        """Restore the plant position, hovering (v = 0); False if there is no plant file."""
        if not self.path.exists() or self.path.stat().st_size != _PLANT_BYTES:
            return False
        state = np.fromfile(self.path, dtype="<f8", count=6)
        if not np.all(np.isfinite(state)):
            return False
        core.p = np.array(state[:3], dtype=float)
        core.v = np.zeros(3)
        return True


def _scalar(a: np.ndarray) -> Any:
    return a.item() if a.ndim == 0 else np.array(a)
