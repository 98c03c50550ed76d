"""Run a soak: a realtime fleet under a soak schedule (`chaos.soak`), its processes' memory watched.

`run_soak` writes the schedule's link faults as the run's chaos plan, flies the fleet in realtime
(`deploy.launcher.fleet.run_fleet`) with the schedule's process faults, and samples, every
``sample_every_s`` and at the start and end, the resident memory (``VmRSS``) and the open file
descriptors of every process the launcher runs -- router, zygote, cloud, each edge, and the
launcher itself -- so a leak shows as growth within one process incarnation.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from chaos.experiment import ProcessFault
from chaos.plan import ChaosPlan
from common.scenario import Scenario
from deploy.launcher.fleet import FleetRecorder, run_fleet
from deploy.launcher.sim import SimResult

__all__ = ["proc_sample", "run_soak"]


SETTLE_S = 2.0  # a process younger than this is not sampled (a fresh fork is not yet what it will be)


def proc_sample(name: str, pid: int, t_s: float) -> dict[str, Any] | None:
    """``{t_s, name, pid, rss_kb, fds}`` of a live process from /proc (None: it is gone, or
    started less than `SETTLE_S` ago)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            started = int(f.read().rsplit(")", 1)[1].split()[19]) / os.sysconf("SC_CLK_TCK")
        with open("/proc/uptime") as f:
            if float(f.read().split()[0]) - started < SETTLE_S:
                return None
        with open(f"/proc/{pid}/status") as f:
            rss = next((int(line.split()[1]) for line in f if line.startswith("VmRSS:")), None)
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, ValueError):
        return None
    if rss is None:  # a zombie has no memory left
        return None
    return {"t_s": t_s, "name": name, "pid": pid, "rss_kb": rss, "fds": fds}


def run_soak(scenario: Scenario, run_dir: Path, plan: ChaosPlan, process_faults: Sequence[ProcessFault], *,
             speed: float = 1.0, sample_every_s: float = 30.0, log_level: str = "WARNING",
             on_batch: Callable[[int, FleetRecorder], None] | None = None) -> tuple[SimResult, list[dict[str, Any]]]:
    """Fly ``scenario`` in realtime with the soak's faults; returns the fleet result and the memory
    samples (`proc_sample` rows; ``t_s`` in simulated seconds)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    plan_path = run_dir / "chaos_plan.toml"
    plan_path.write_text(plan.dumps(), encoding="utf-8")
    samples: list[dict[str, Any]] = []
    last = [-1e9]

    def sample(done: int, rec: FleetRecorder) -> None:
        t = done * scenario.dt
        now = time.monotonic()
        if now - last[0] >= sample_every_s or done >= scenario.steps:
            last[0] = now
            pids = {**rec.live_pids(), "launcher": os.getpid()}
            samples.extend(s for s in (proc_sample(n, p, t) for n, p in sorted(pids.items())) if s is not None)
        if on_batch is not None:
            on_batch(done, rec)

    result = run_fleet(scenario, run_dir, realtime=True, speed=speed, chaos_plan=plan_path,
                       process_faults=list(process_faults), on_batch=sample, log_level=log_level)
    return result, samples
