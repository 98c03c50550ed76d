"""`neurotwin fleet up`: a router, a cloud and one edge process per UAV, on loopback, in lockstep.

The launcher (this process) starts every service as its own OS process (``subprocess``, never
fork), waits for their liveliness tokens, then acts as the lockstep clock and the recorder:

- clock: one `Tick` per batch of `common.clock.batch_plan`; tick ``j`` names the state batch
  ``j-1`` of every edge, which the cloud must hold before it re-anchors its twins, and an edge
  steps tick ``j`` only with the cloud's manifest of tick ``j``; so the clock may run up to
  ``TICK_WINDOW`` ticks ahead of the slowest edge without changing a single number;
- recorder: subscribes to the control link (``uav/*/ref``, ``uav/*/state``) to count messages and
  payload bytes, and to the edges' flight logs and the cloud's record, and fills the same
  `FlightRecord` the sim fills.

At the end (success, failure or Ctrl-C) every process it started is stopped (SIGTERM, then
SIGKILL) and waited for; their logs are in ``<run>/logs``. A process that dies is reported with its
name and exit status.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common import auth, harness, protocol
from common.clock import batch_plan
from common.protocol import DecodeStats
from common.records import MODE_CODES, FlightRecord
from common.scenario import Scenario, dumps
from common.transport import ZenohTransport, free_loopback_port
from deploy.sim import LinkCounters, SimResult

START_TIMEOUT_S = 60.0
STEP_TIMEOUT_S = 30.0
TICK_WINDOW = 8  # ticks the clock may send ahead of the slowest edge


class FleetError(RuntimeError):
    """The fleet could not start or run; the message says which process and why."""


@dataclass
class ManagedProcess:
    name: str
    popen: subprocess.Popen
    log_path: Path
    planned_exit: bool = False

    def tail(self, lines: int = 5) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


@dataclass
class ProcessGroup:
    """The OS processes one launcher started; `stop_all` leaves none behind."""

    log_dir: Path
    procs: list[ManagedProcess] = field(default_factory=list)

    def start(self, name: str, argv: list[str]) -> ManagedProcess:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "wb") as log:
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            popen = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)
        proc = ManagedProcess(name, popen, log_path)
        self.procs.append(proc)
        return proc

    stopping: bool = False  # set once the stop tick is out: services then exit 0 by themselves

    def deaths(self) -> list[ManagedProcess]:
        """Processes that exited without being told to."""
        return [p for p in self.procs if not p.planned_exit and p.popen.poll() is not None
                and not (self.stopping and p.popen.returncode == 0)]

    def check(self) -> None:
        dead = self.deaths()
        if dead:
            p = dead[0]
            detail = p.tail()
            raise FleetError(f"process {p.name} exited with status {p.popen.returncode}"
                             + (f":\n{detail}" if detail else ""))

    def stop_all(self, grace_s: float = 5.0) -> None:
        for p in self.procs:
            p.planned_exit = True
            if p.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.popen.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in self.procs:
            try:
                p.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.popen.pid, signal.SIGKILL)
                p.popen.wait(timeout=5)


class FleetRecorder:
    """Fills a `FlightRecord` from the wire and counts control-link traffic (callbacks stay tiny)."""

    def __init__(self, transport: ZenohTransport, scenario: Scenario, fleet: str):
        n = scenario.n_uavs
        self.scenario = scenario
        self.record = FlightRecord(n=n, steps=scenario.steps, dt=scenario.dt)
        self.counters = LinkCounters(n)
        self.stats = DecodeStats()
        self.cond = threading.Condition()
        self.state_seen: dict[int, set[int]] = {i: set() for i in range(1, n + 1)}  # uav -> state seqs
        self.log_steps: dict[int, int] = {i: 0 for i in range(1, n + 1)}  # steps of flight log received
        self.cloud_steps = 0  # steps of cloud record received
        self.summaries: dict[int, harness.EdgeSummary] = {}
        self.alive: set[str] = set()
        self.steps_done = 0
        self.subs = [
            transport.subscribe(protocol.states_wildcard(fleet), self._on_state),
            transport.subscribe(harness.flight_log_key(fleet, "*"), self._on_log),
            transport.subscribe(protocol.refs_wildcard(fleet), self._on_ref),
            transport.subscribe(harness.cloud_record_key(fleet), self._on_cloud_record),
            transport.subscribe(harness.edge_summary_key(fleet, "*"), self._on_summary),
            transport.watch_liveliness(protocol.fleet_prefix(fleet) + "/**", self._on_alive),
        ]

    def _on_alive(self, key: str, alive: bool) -> None:
        with self.cond:
            (self.alive.add if alive else self.alive.discard)(key)
            self.cond.notify_all()

    def _on_ref(self, key: str, payload: bytes) -> None:
        uav = protocol.uav_id_from_key(key)
        if uav is not None and 1 <= uav <= self.scenario.n_uavs:
            with self.cond:
                self.counters.ref_msgs[uav - 1] += 1
                self.counters.ref_bytes[uav - 1] += len(payload)

    def _on_state(self, key: str, payload: bytes) -> None:
        """Control-link telemetry: counted, and its seq marks the edge's batch done (the flight data
        comes from the log)."""
        uav = protocol.uav_id_from_key(key)
        b = self.stats.decode(protocol.decode_state, payload, uav=uav)
        if b is None or b.uav > self.scenario.n_uavs:
            return
        with self.cond:
            self.counters.state_msgs[b.uav - 1] += 1
            self.counters.state_bytes[b.uav - 1] += len(payload)
            self.state_seen[b.uav].add(b.seq)
            self.cond.notify_all()

    def _on_log(self, key: str, payload: bytes) -> None:
        b = self.stats.decode(protocol.decode_state, payload)
        if b is None or b.uav > self.scenario.n_uavs or b.step0 + b.n > self.scenario.steps:
            return
        i, k0, n = b.uav - 1, b.step0, b.n
        rec = self.record
        with self.cond:
            rec.edge_p[k0:k0 + n + 1, i] = b.p
            rec.edge_v[k0:k0 + n + 1, i] = b.v
            rec.u_hat[k0:k0 + n, i] = b.u_hat
            rec.spikes[k0:k0 + n, i] = b.spikes
            rec.mode[k0:k0 + n, i] = MODE_CODES[b.mode]
            self.log_steps[b.uav] += n
            self.cond.notify_all()

    def _on_cloud_record(self, key: str, payload: bytes) -> None:
        c = self.stats.decode(harness.decode_cloud_record, payload)
        if c is None or c.uavs != self.scenario.n_uavs or c.step0 + c.n > self.scenario.steps:
            return
        rec, k0, n = self.record, c.step0, c.n
        with self.cond:
            rec.u[k0:k0 + n] = c.u
            rec.targets[k0:k0 + n] = c.targets
            rec.twin_p[k0:k0 + n + 1] = c.twin_p
            rec.twin_v[k0:k0 + n + 1] = c.twin_v
            rec.ref_sent[k0:k0 + n] = c.sent
            self.cloud_steps += n
            self.cond.notify_all()

    def _on_summary(self, key: str, payload: bytes) -> None:
        s = self.stats.decode(harness.decode_edge_summary, payload)
        if s is not None:
            with self.cond:
                self.summaries[s.uav] = s
                self.cond.notify_all()

    def wait(self, ready: Callable[[], bool], timeout_s: float, procs: ProcessGroup, what: str) -> None:
        """Wait until ``ready()``; raise `FleetError` if a process dies or the timeout passes."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not ready():
                left = deadline - time.monotonic()
                if left <= 0:
                    procs.check()
                    raise FleetError(f"timed out after {timeout_s:g} s waiting for {what}")
                self.cond.wait(min(left, 0.25))
                if not ready():
                    procs.check()

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def python_argv(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def run_fleet(
    scenario: Scenario,
    run_dir: Path,
    *,
    connect: str | None = None,
    fleet: str = "default",
    on_batch: Callable[[int, FleetRecorder], None] | None = None,
    log_level: str = "WARNING",
) -> SimResult:
    """Launch and run the whole fleet; returns the same result type as `deploy.sim.run_sim`."""
    protocol.validate_fleet(fleet)
    t0 = time.perf_counter()
    run_dir.mkdir(parents=True, exist_ok=True)
    scenario_path = run_dir / "scenario.toml"
    scenario_path.write_text(dumps(scenario), encoding="utf-8")
    procs = ProcessGroup(run_dir / "logs")
    transport: ZenohTransport | None = None
    recorder: FleetRecorder | None = None
    try:
        if connect is None:
            endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
            procs.start("router", python_argv("deploy.router", "--listen", endpoint))
        else:
            endpoint = connect
        key_file = run_dir / "fleet.key"  # a fresh fleet key per run (mode 0600): the cloud signs, edges verify
        key_file.unlink(missing_ok=True)
        auth.write_key_file(key_file)
        common_args = ["--connect", endpoint, "--fleet", fleet, "--scenario-file", str(scenario_path),
                       "--log-level", log_level, "--fleet-key-file", str(key_file)]
        procs.start("cloud", python_argv("deploy.process", "cloud", *common_args))
        for uav in scenario.uav_ids:
            procs.start(f"edge{uav}", python_argv("deploy.process", "edge", "--uav", str(uav), *common_args))
        transport = ZenohTransport.connect([endpoint])
        recorder = FleetRecorder(transport, scenario, fleet)
        wanted = {protocol.cloud_alive_key(fleet)} | {protocol.uav_alive_key(fleet, u) for u in scenario.uav_ids}
        rec = recorder
        recorder.wait(lambda: wanted <= rec.alive, START_TIMEOUT_S, procs, "every service's liveliness token")
        t_start = time.perf_counter() - t0

        t1 = time.perf_counter()
        batches = batch_plan(scenario.schedule, scenario.steps)
        ids = scenario.uav_ids
        sent = 0
        for j, (k0, n) in enumerate(batches):
            # ticks run ahead of the fleet by a window: the services' explicit waits (the cloud on
            # the telemetry a tick names, an edge on the cloud's manifest) keep the run
            # deterministic, and the clock is off the critical path
            while sent < len(batches) and sent < j + TICK_WINDOW:
                s0, sn = batches[sent]
                need = {u: sent - 1 for u in ids} if sent > 0 else {}
                transport.put(protocol.tick_key(fleet),
                              protocol.Tick(seq=sent, step0=s0, n=sn, need_states=need).encode())
                sent += 1
            recorder.wait(lambda j=j: all(j in rec.state_seen[u] for u in ids),
                          STEP_TIMEOUT_S, procs, f"tick {j} (steps {k0}..{k0 + n - 1})")
            recorder.steps_done = k0 + n
            if on_batch is not None:
                on_batch(k0 + n, recorder)
        procs.stopping = True
        transport.put(protocol.tick_key(fleet),
                      protocol.Tick(seq=len(batches), step0=scenario.steps, n=0, stop=True).encode())
        steps = scenario.steps
        recorder.wait(lambda: len(rec.summaries) == len(ids) and rec.cloud_steps >= steps
                      and all(rec.log_steps[u] >= steps for u in ids),
                      STEP_TIMEOUT_S, procs, "the edges' summaries and the flight records")
        t_step = time.perf_counter() - t1
    finally:
        if recorder is not None:
            recorder.close()
        if transport is not None:
            transport.close()
        procs.stop_all()

    sums = [recorder.summaries[u] for u in ids]
    raster_parts = [np.column_stack([s.raster_steps, np.full(len(s.raster_steps), s.uav), s.raster_neurons])
                    for s in sums if len(s.raster_steps)]
    raster = np.concatenate(raster_parts) if raster_parts else np.zeros((0, 3), dtype=np.int64)
    return SimResult(
        record=recorder.record, counters=recorder.counters, raster=raster,
        neurons=[s.neurons for s in sums], weight_updates=[s.weight_updates for s in sums],
        snn_ops=[s.snn_ops for s in sums], ann_ops_per_step=[s.ann_ops_per_step for s in sums],
        timings={"startup_s": t_start, "stepping_s": t_step, "rejected": recorder.stats.rejected_total,
                 "edge_rejected": sum(s.rejected for s in sums)},
    )
