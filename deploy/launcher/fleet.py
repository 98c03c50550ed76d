"""`neurotwin fleet up`: a router, a cloud and one edge process per UAV, on loopback, in lockstep.

The launcher (this process) starts every service as its own OS process (``subprocess``, never
fork), waits for their liveliness tokens, then acts as the lockstep clock and the recorder:

- clock: one `Tick` per batch of `common.clock.batch_plan`; tick ``j`` names the state batch
  ``j-1`` of every edge, which the cloud must hold before it re-anchors its twins, and an edge
  steps tick ``j`` only with its references of tick ``j`` (its step-0 reference, or the cloud's
  manifest for it); so the clock may run ahead of the slowest edge, ``TICK_WINDOW`` ticks or more,
  sent ``TICK_BUNDLE`` to a message, without changing a single number;
- recorder: subscribes to the edges' flight logs and the cloud's record, and fills the same
  `FlightRecord` the sim fills. It does not subscribe to the control link: each delivery through
  the router costs the fleet a few hundred microseconds of CPU, and a subscription to every
  reference and every telemetry message would add two per UAV and batch (about 30 % of flock6's
  stepping time). The control link is counted where it is sent: references (cloud -> edge) from
  the cloud's record, which carries each reference's payload size; telemetry (edge -> cloud) from
  the edges' flight-log chunks, which carry the messages and bytes the edge put.
- progress: tick ``j`` is done when the cloud's manifest of a tick after ``j`` is out (the cloud had
  every telemetry that tick names, so every edge had finished ``j``; the cloud reports it once a
  tick bundle, on ``sim/cloud/progress``, and the clock waits about once a bundle), or -- when
  the cloud is down -- when every member's `Ack` (``sim/edge/<id>/ack``) or flight-log chunk says
  it finished ``j``. The stop tick goes out with the last bundle, so the last tick is done when
  the edges' final log chunks are in.

In lockstep the edge processes run under Linux's ``SCHED_BATCH`` (`deploy.launcher.zygote.batch_scheduling`):
a batch wakes every edge, and a woken edge that preempts the running process costs both their caches.

At the end (success, failure or Ctrl-C) every process it started is stopped (SIGTERM, then
SIGKILL) and waited for; their logs are in ``<run>/logs``. A process that dies is reported with its
name and exit status.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chaos.experiment import ProcessFault
from common import auth, harness, protocol
from common.clock import batch_plan
from common.endpoints import EndpointError, load_config
from common.protocol import DecodeStats
from common.records import MODE_CODES, FlightRecord, saturated_fraction
from common.scenario import Scenario, dumps
from common.transport import ZenohTransport, free_loopback_port, zenoh_client_config
from deploy.launcher.sim import LinkCounters, SimResult
from deploy.launcher.zygote import ForkedProcess, Zygote, ZygoteError, batch_scheduling, die_with_parent

log = logging.getLogger("neurotwin.fleet")

START_TIMEOUT_S = 60.0
STEP_TIMEOUT_S = 30.0
# The clock sends ticks TICK_WINDOW ahead of the slowest edge, TICK_BUNDLE to a message; each
# bundle carries the liveliness view of when it was issued, so a membership change shows in the
# ticks after those already out (up to ~TICK_WINDOW + TICK_BUNDLE ticks later). Bundles of 8
# instead of 4 halve the tick deliveries: flock6 stepping -0.3 s (3 of 4 interleaved pairs).
TICK_WINDOW = 16  # ticks the clock sends ahead of the slowest edge (at least)
TICK_BUNDLE = 8  # ticks per message on sim/tick (each service gets one delivery per bundle)
RESEND_S = 5.0  # a tick not done after this long is sent again (answered from the services' caches);
# after a router restart the outstanding ticks are re-sent at once (messages in flight were lost)
LEASE_MS = 2000  # Zenoh lease of every session: a frozen (SIGSTOP) process is seen gone after ~2 s
# Zenoh's async runtimes in every process the launcher starts: one worker thread each instead of
# two (the layout Zenoh's own latency benchmarks use). Fewer threads to wake on a 2-core host:
# flock6 143 -> 113 context switches a batch, stepping -0.25 s median (6 of 6 interleaved pairs).
# All runtimes on a single thread ("handover") halved the switches but stalled 2 of 4 runs ~30 s.
ZENOH_RUNTIME = "(app: (worker_threads: 1), rx: (worker_threads: 1), tx: (worker_threads: 1), " \
                "acc: (worker_threads: 1), net: (worker_threads: 1))"


class FleetError(RuntimeError):
    """The fleet could not start or run; the message says which process and why."""


@dataclass
class ManagedProcess:
    name: str
    popen: subprocess.Popen | ForkedProcess
    log_path: Path
    planned_exit: bool = False

    def tail(self, lines: int = 5) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


def child_env() -> dict[str, str]:
    """The environment of every process the launcher starts (the user's own settings win): one
    worker thread per Zenoh runtime (`ZENOH_RUNTIME`); numpy's BLAS on one thread, so the zygote
    is single-threaded and may fork (`deploy.launcher.zygote`; the services' small matrices never gain from
    BLAS threads)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def _die_with_parent_batch() -> None:
    """Popen ``preexec_fn`` of a process started under SCHED_BATCH."""
    die_with_parent()
    batch_scheduling()


@dataclass
class ProcessGroup:
    """The OS processes one launcher started; `stop_all` leaves none behind."""

    log_dir: Path
    procs: list[ManagedProcess] = field(default_factory=list)
    zygote: Zygote | None = None  # set: services (`python -m deploy.launcher.process ...`) are forked from it
    batch: set[str] = field(default_factory=set)  # names started under SCHED_BATCH (zygote.batch_scheduling)

    def start_zygote(self, run_dir: Path) -> None:
        """Start a zygote (`deploy.launcher.zygote`) to fork the services from; its preload runs meanwhile."""
        self.zygote = Zygote.start(run_dir, self.log_dir / "zygote.log", child_env(), preexec_fn=die_with_parent)

    def start(self, name: str, argv: list[str]) -> ManagedProcess:
        """Start process ``name`` (again, on a restart: the same scheduling policy, ``batch``)."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        batch = name in self.batch
        popen = self._fork(name, argv, log_path, batch)
        # every process gets its own process group (the launcher signals it with killpg; a Ctrl-C in
        # the terminal reaches only the launcher, which stops them all) in the launcher's session. A
        # session of its own (setsid), as before, was also a scheduler autogroup each (Linux's
        # CONFIG_SCHED_AUTOGROUP, on here): 9-17 groups taking turns on 2 CPUs cost flock6 stepping
        # 0.48 s (6 of 6 interleaved pairs; deploy15 0.30 s, 4 of 4) and 0.65 s of CPU
        if popen is None:
            with open(log_path, "ab") as log:  # append: a restarted process keeps its predecessor's log
                popen = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                         env=child_env(), process_group=0,
                                         preexec_fn=_die_with_parent_batch if batch else die_with_parent)
        proc = ManagedProcess(name, popen, log_path)
        self.procs.append(proc)
        return proc

    def _fork(self, name: str, argv: list[str], log_path: Path, batch: bool) -> ForkedProcess | None:
        """A service forked from the zygote, or None (no zygote, not a service, or the zygote failed:
        then it is closed and every later process starts as a fresh interpreter)."""
        if self.zygote is None or argv[:3] != [sys.executable, "-m", "deploy.launcher.process"]:
            return None
        try:
            return self.zygote.fork(name, argv[2], argv[3:], log_path, batch=batch)
        except ZygoteError as exc:
            log.warning("zygote: %s; starting fresh interpreters instead", exc)
            self.close_zygote()
            return None

    def close_zygote(self) -> None:
        """End the zygote; its log stays only if it has something in it (a failed preload)."""
        zygote, self.zygote = self.zygote, None
        if zygote is not None:
            zygote.close()
            with contextlib.suppress(OSError):
                if zygote.log_path.stat().st_size == 0:
                    zygote.log_path.unlink()

    stopping: bool = False  # set once the stop tick is out: services then exit 0 by themselves
    recorder: FleetRecorder | None = None

    def get(self, name: str) -> ManagedProcess | None:
        """The newest process started under ``name``."""
        found = [p for p in self.procs if p.name == name]
        return found[-1] if found else None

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
        self.close_zygote()


class FleetRecorder:
    """Fills a `FlightRecord` from the wire and counts control-link traffic (callbacks stay tiny)."""

    def __init__(self, transport: ZenohTransport, scenario: Scenario, fleet: str):
        n = scenario.n_uavs
        self.scenario = scenario
        self.fleet = fleet
        self.record = FlightRecord(n=n, steps=scenario.steps, dt=scenario.dt)
        self.counters = LinkCounters(n)
        self.stats = DecodeStats()
        self.cond = threading.Condition()
        self.edge_done: dict[int, int] = dict.fromkeys(range(1, n + 1), -1)  # uav -> last tick it finished
        self.cloud_done = -1  # the last tick every edge the cloud waited for had finished
        self.wake_at = -1  # a manifest wakes the waiting clock once cloud_done reaches this
        self.alive_changes = 0  # liveliness events seen (the clock looks for dead processes on a change)
        self.alive_before_router: set[str] = set()
        self.chaos_stats: dict[str, Any] = {}  # role -> chaos.commands.ChaosStats
        self.log_steps: dict[int, int] = {i: 0 for i in range(1, n + 1)}  # steps of flight log received
        self.cloud_steps = 0  # steps of cloud record received
        self.summaries: dict[int, harness.EdgeSummary] = {}
        self.alive: set[str] = set()
        self._cloud_key = protocol.cloud_alive_key(fleet)
        self.cloud_epoch = 0  # appearances of the cloud's token seen
        self.steps_done = 0
        self.subs = [
            transport.subscribe(harness.progress_key(fleet), self._on_manifest),
            transport.subscribe(harness.edge_ack_key(fleet, "*"), self._on_ack),
            transport.subscribe(harness.flight_log_key(fleet, "*"), self._on_log),
            transport.subscribe(harness.cloud_record_key(fleet), self._on_cloud_record),
            transport.subscribe(harness.edge_summary_key(fleet, "*"), self._on_summary),
            transport.subscribe(protocol.chaos_key(fleet, "stats", "*"), self._on_chaos_stats),
            transport.watch_liveliness(protocol.fleet_prefix(fleet) + "/**", self._on_alive),
        ]

    def _on_alive(self, key: str, alive: bool) -> None:
        with self.cond:
            if alive and key == self._cloud_key and key not in self.alive:
                self.cloud_epoch += 1  # a (re)appeared cloud (`protocol.Tick.cloud_epoch`)
            (self.alive.add if alive else self.alive.discard)(key)
            self.alive_changes += 1
            self.cond.notify_all()

    def _on_manifest(self, key: str, payload: bytes) -> None:
        """The cloud's manifest of tick ``j``: it had the telemetry of ``j-1`` it waited for."""
        m = self.stats.decode(harness.decode_manifest, payload)
        if m is not None and m.tick_seq - 1 > self.cloud_done:
            with self.cond:
                self.cloud_done = m.tick_seq - 1
                if self.cloud_done >= self.wake_at:  # else the clock is not waiting for this one
                    self.cond.notify_all()

    def _on_ack(self, key: str, payload: bytes) -> None:
        """An edge finished a tick (sent while the cloud is down); its key names the edge."""
        ack = self.stats.decode(protocol.decode_ack, payload)
        if ack is None:
            return
        digits = ack.name.removeprefix("edge-")
        uav = int(digits) if digits.isdigit() and len(digits) < 8 else -1
        if uav not in self.edge_done or ack.name != harness.edge_ack_name(uav) \
                or key != harness.edge_ack_key(self.fleet, uav):
            self.stats.reject(protocol.ProtocolError(f"ack {ack.name[:20]!r} on {key[:80]}: no edge of this fleet",
                                                     "name"))
            return
        with self.cond:
            self.edge_done[uav] = max(self.edge_done[uav], ack.tick_seq)
            self.cond.notify_all()

    def _on_log(self, key: str, payload: bytes) -> None:
        """A flight-log chunk: the edge's per-step record, its telemetry counts and progress."""
        chunk = self.stats.decode(harness.decode_edge_log, payload)
        if chunk is None or chunk.batch.uav > self.scenario.n_uavs or chunk.batch.last_step > self.scenario.steps:
            return
        if key != harness.flight_log_key(self.fleet, chunk.batch.uav):
            self.stats.reject(protocol.ProtocolError(f"UAV {chunk.batch.uav}'s log on {key[:80]}", "uav"))
            return
        b = chunk.batch
        i, k0, n = b.uav - 1, b.step0, b.n
        rec = self.record
        with self.cond:
            rec.edge_p[k0:k0 + n + 1, i] = b.p
            rec.edge_v[k0:k0 + n + 1, i] = b.v
            rec.u_hat[k0:k0 + n, i] = b.u_hat
            rec.spikes[k0:k0 + n, i] = b.spikes
            rec.mode[k0:k0 + n, i] = chunk.modes
            self.counters.state_msgs[i] += chunk.tele_msgs  # edge -> cloud traffic, counted where it was sent
            self.counters.state_bytes[i] += chunk.tele_bytes
            self.log_steps[b.uav] += n
            self.edge_done[b.uav] = max(self.edge_done[b.uav], chunk.tick_seq)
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
            if c.ref_bytes is not None:  # cloud -> edge traffic, counted from what the cloud sent
                self.counters.ref_msgs += (c.ref_bytes > 0).sum(axis=0)
                self.counters.ref_bytes += c.ref_bytes.sum(axis=0, dtype=np.int64)
            self.cloud_steps += n
            self.cond.notify_all()

    def _on_chaos_stats(self, key: str, payload: bytes) -> None:
        from chaos.commands import decode_stats

        stats = self.stats.decode(decode_stats, payload)
        if stats is not None:
            with self.cond:
                self.chaos_stats[stats.role] = stats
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
        checked, seen_changes = time.monotonic(), self.alive_changes
        with self.cond:
            while not ready():
                now = time.monotonic()
                left = deadline - now
                if left <= 0:
                    procs.check()
                    raise FleetError(f"timed out after {timeout_s:g} s waiting for {what}")
                # look for dead processes when a liveliness token came or went, and a few times a
                # second -- not at every wake (each look is a waitpid per process)
                if seen_changes != self.alive_changes or now - checked >= 0.25:
                    procs.check()
                    checked, seen_changes = now, self.alive_changes
                self.cond.wait(min(left, 0.25))
        if seen_changes != self.alive_changes:
            procs.check()

    def fill_modes(self) -> None:
        """Steps with no logged position (the edge was down, or its log was lost) are ``down``; the
        others have the mode the edge logged."""
        rec = self.record
        rec.mode[np.isnan(rec.edge_p[1:, :, 0])] = MODE_CODES["down"]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def stop_viewer(procs: ProcessGroup, grace_s: float = 6.0) -> None:
    """SIGTERM the live view (if any) and give it ``grace_s`` to serve what it still has queued."""
    p = procs.get("viewer")
    if p is None or p.popen.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(p.popen.pid, signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        p.popen.wait(timeout=grace_s)


def wait_listening(procs: ProcessGroup, name: str, port: int, timeout_s: float) -> None:
    """Wait until process ``name`` accepts TCP connections on loopback ``port``; `FleetError` if it
    exits first or the timeout passes."""
    import socket

    deadline = time.monotonic() + timeout_s
    p = procs.get(name)
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        if p is not None and p.popen.poll() is not None:
            raise FleetError(f"process {name} exited with status {p.popen.returncode}:\n{p.tail()}")
        if time.monotonic() > deadline:
            raise FleetError(f"timed out after {timeout_s:g} s waiting for {name} to listen on port {port}")
        time.sleep(0.1)


def python_argv(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def _newest(procs: ProcessGroup) -> list[ManagedProcess]:
    """The newest process of every name (a restarted process replaces its predecessor)."""
    newest: dict[str, ManagedProcess] = {}
    for p in procs.procs:
        newest[p.name] = p
    return list(newest.values())


def edge_groups(ids: list[int], per_process: int) -> list[list[int]]:
    """UAV ids split into consecutive groups of ``per_process`` (one edge host process each)."""
    return [ids[i:i + per_process] for i in range(0, len(ids), per_process)]


def edge_process_name(group: list[int]) -> str:
    return f"edge{group[0]}" if len(group) == 1 else f"edges{group[0]}-{group[-1]}"


def _members(rec: FleetRecorder, fleet: str, ids: list[int]) -> tuple[list[int], bool, int]:
    """The clock's liveliness view: UAVs whose edge is up, whether the cloud is, and its epoch."""
    with rec.cond:
        alive, epoch = set(rec.alive), rec.cloud_epoch
    return ([u for u in ids if protocol.uav_alive_key(fleet, u) in alive], protocol.cloud_alive_key(fleet) in alive,
            epoch)


def _tokens_of(target: str, fleet: str, ids: list[int], rec: FleetRecorder) -> set[str]:
    """Liveliness tokens that show ``target`` is back (the router: every token alive before)."""
    if target == "cloud":
        return {protocol.cloud_alive_key(fleet)}
    if target == "router":
        with rec.cond:
            return set(rec.alive_before_router) or {protocol.cloud_alive_key(fleet)}
    return {protocol.uav_alive_key(fleet, int(target.split(":", 1)[1]))}


def kit_role_configs(launcher_config: Path, ids: Sequence[int]) -> dict[str, Path]:
    """The client configs beside ``launcher_config`` (a kit of `neurotwin certs`): ``cloud`` and
    ``edge-<id>`` for every UAV, or {} when there is no cloud.json5 there (then every service uses
    ``launcher_config`` itself). `common.endpoints.EndpointError` for a bad file, or a kit without
    one of the UAVs."""
    load_config(launcher_config)
    folder = Path(launcher_config).parent
    if not (folder / "cloud.json5").is_file():
        return {}
    roles = {"cloud": folder / "cloud.json5"} | {f"edge-{u}": folder / f"edge-{u}.json5" for u in ids}
    missing = [name for name, path in roles.items() if not path.is_file()]
    if missing:
        raise EndpointError(f"the kit in {folder} has no {', '.join(m + '.json5' for m in missing)} "
                            "(add UAVs with `neurotwin certs KIT --add-uavs ...`)")
    for path in roles.values():
        load_config(path)
    return roles


def _role_args(roles: dict[str, Path], role: str, zenoh_config: Path | None) -> list[str]:
    if zenoh_config is None:
        return []
    return ["--zenoh-config", str(roles.get(role, zenoh_config))]


def run_fleet(
    scenario: Scenario,
    run_dir: Path,
    *,
    connect: str | None = None,
    fleet: str = "default",
    on_batch: Callable[[int, FleetRecorder], None] | None = None,
    log_level: str = "WARNING",
    process_faults: Sequence[ProcessFault] = (),
    chaos_plan: Path | None = None,
    lease_ms: int = LEASE_MS,
    realtime: bool = False,
    speed: float = 1.0,
    agents_per_process: int = 1,
    fork_services: bool = True,
    direct_links: bool = False,
    zenoh_config: Path | None = None,
    connect_timeout_s: float = START_TIMEOUT_S,
    view_port: int | None = None,
    view_stride: int = 1,
) -> SimResult:
    """Launch and run the whole fleet; returns the same result type as `deploy.launcher.sim.run_sim`.

    ``fork_services``: fork the cloud and edge processes from one preloaded interpreter
    (`deploy.launcher.zygote`: the same processes, each its own, without ~0.25 s of imports each); False
    starts every one as a fresh interpreter. ``direct_links`` (embedded router only): the cloud and
    edges are Zenoh peers on loopback, linked straight to each other (`zenoh_peer_config`): the
    control link skips the router, so a router fault no longer cuts it. ``zenoh_config``: the
    launcher's client json5 (a kit's launcher.json5, `kit_role_configs`): the router it names is
    used, the services get their roles' files; ``connect_timeout_s`` bounds the wait for an outside
    router (`common.endpoints.ConnectError`). ``view_port``: also start the live view (`neurotwin
    view`, a subscribe-only Zenoh client at lower CPU priority; with a kit, its ``monitor.json5``)
    serving the Foxglove WebSocket protocol on that loopback port (every ``view_stride``-th step);
    the clock starts once it listens. Its death after that does not stop the fleet.

    ``process_faults`` (`chaos.experiment.ProcessFault`: ``kill`` = SIGKILL, ``pause`` = SIGSTOP,
    ``resume`` = SIGCONT, ``restart`` = kill if running and start again) are applied as the run
    reaches their step; ``chaos_plan`` (a chaos plan
    TOML) makes every service's transport a `chaos.link.ChaosTransport`. Membership follows
    liveliness: a dead edge is not waited for, a restarted one rejoins (from its checkpoint)."""
    protocol.validate_fleet(fleet)
    t0 = time.perf_counter()
    run_dir.mkdir(parents=True, exist_ok=True)
    scenario_path = run_dir / "scenario.toml"
    scenario_path.write_text(dumps(scenario), encoding="utf-8")
    for stale in ("checkpoints", "logs"):  # a reused run folder must not resume an older run's agents
        shutil.rmtree(run_dir / stale, ignore_errors=True)
    (run_dir / "checkpoints").mkdir()
    procs = ProcessGroup(run_dir / "logs")
    transport: ZenohTransport | None = None
    recorder: FleetRecorder | None = None
    argv: dict[str, list[str]] = {}
    hosts: dict[str, str] = {"cloud": "cloud", "router": "router"}  # fault target -> process name
    ids = scenario.uav_ids
    if agents_per_process < 1:
        raise FleetError(f"--agents-per-process must be >= 1 (got {agents_per_process})")
    if direct_links and (connect is not None or zenoh_config is not None):
        raise FleetError("--direct-links needs the embedded router (its peers listen on loopback), not --connect")
    roles = kit_role_configs(zenoh_config, ids) if zenoh_config is not None else {}
    applied: list[dict] = []
    try:
        if fork_services:  # first: its preload runs while the router starts
            procs.start_zygote(run_dir)
        if connect is None and zenoh_config is None:
            endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
            argv["router"] = python_argv("deploy.launcher.router", "--listen", endpoint)
            procs.start("router", argv["router"])
        else:  # an outside router: reach it before starting anything (a clear error, not a hang)
            endpoint = connect
            transport = ZenohTransport(zenoh_client_config([connect] if connect else [], lease_ms=lease_ms,
                                                           config_file=str(zenoh_config) if zenoh_config else None,
                                                           connect_timeout_ms=int(connect_timeout_s * 1000)))
        key_file = run_dir / "fleet.key"  # a fresh fleet key per run (mode 0600): the cloud signs, edges verify
        key_file.unlink(missing_ok=True)
        auth.write_key_file(key_file)
        common_args = ["--connect", endpoint] if endpoint else []
        common_args += ["--fleet", fleet, "--scenario-file", str(scenario_path),
                       "--log-level", log_level, "--fleet-key-file", str(key_file), "--lease-ms", str(lease_ms),
                       "--connect-timeout", str(START_TIMEOUT_S)]  # the launcher waits for the router itself
        if chaos_plan is None:  # every fleet has chaos links (an empty plan), so `chaos inject` works
            chaos_plan = run_dir / "chaos_plan.toml"
            if not chaos_plan.exists():
                chaos_plan.write_text("# no planned faults; runtime commands (neurotwin chaos inject) apply\n")
        common_args += ["--chaos-plan", str(chaos_plan)]
        if realtime:
            common_args += ["--realtime"]
        if direct_links:
            common_args += ["--direct-links"]
        argv["cloud"] = python_argv("deploy.launcher.process", "cloud", *common_args, *_role_args(roles, "cloud",
                                                                                                  zenoh_config))
        procs.start("cloud", argv["cloud"])
        for group in edge_groups(ids, agents_per_process):
            name = edge_process_name(group)
            if not realtime:
                # lockstep: the edges' wake-ups do not preempt (SCHED_BATCH, `zygote.batch_scheduling`);
                # measured: deploy15 stepping -12 % (7 of 8 interleaved pairs), flock6 -8.5 % (6 of 6).
                # Not in realtime, where an edge's wake-up is due on the wall clock; not the cloud
                # or router, on every batch's critical path (no gain measured for the cloud)
                procs.batch.add(name)
            spec = str(group[0]) if len(group) == 1 else f"{group[0]}-{group[-1]}"
            argv[name] = python_argv("deploy.launcher.process", "edge", "--uav", spec, *common_args,
                                     "--checkpoint-dir", str(run_dir / "checkpoints"),
                                     *_role_args(roles, f"edge-{group[0]}", zenoh_config))
            procs.start(name, argv[name])
            for uav in group:
                hosts[f"edge:{uav}"] = name
        if view_port is not None:
            monitor = zenoh_config.parent / "monitor.json5" if zenoh_config is not None else None
            where = ["--connect", endpoint] if endpoint else \
                ["--zenoh-config", str(monitor if monitor is not None and monitor.is_file() else zenoh_config)]
            argv["viewer"] = python_argv("deploy.cli.main", "view", *where, "--fleet", fleet,
                                         "--port", str(view_port), "--scenario-file", str(scenario_path),
                                         "--stats", str(run_dir / "view_stats.json"), "--nice", "10",
                                         "--stride", str(view_stride))
            procs.start("viewer", argv["viewer"]).planned_exit = True
        if transport is None:
            transport = ZenohTransport.connect([endpoint], lease_ms=lease_ms)
        recorder = FleetRecorder(transport, scenario, fleet)
        procs.recorder = recorder
        wanted = {protocol.cloud_alive_key(fleet)} | {protocol.uav_alive_key(fleet, u) for u in ids}
        rec = recorder
        recorder.wait(lambda: wanted <= rec.alive, START_TIMEOUT_S, procs, "every service's liveliness token")
        if view_port is not None:
            wait_listening(procs, "viewer", view_port, START_TIMEOUT_S)
        t_start = time.perf_counter() - t0

        t1 = time.perf_counter()
        faults = sorted(process_faults, key=lambda f: f.step)
        if realtime:
            applied = _run_realtime(transport, recorder, procs, argv, hosts, scenario, fleet, faults, speed, on_batch)
            batches: list[tuple[int, int]] = []
        else:
            batches = batch_plan(scenario.schedule, scenario.steps)
            ticks: list[protocol.Tick] = []
            members_of: list[list[int]] = []
            unconfirmed: list[int] = []  # ticks passed without waiting for them (confirmed by the next wait)

            def send_ticks(first: int) -> None:
                """(Re-)send the issued ticks from ``first`` on, in bundles."""
                for b in range(first, len(ticks), TICK_BUNDLE):
                    bundle = protocol.TickBundle(tuple(ticks[b:b + TICK_BUNDLE]))
                    transport.put(protocol.tick_key(fleet), bundle.encode())

            for j, (k0, n) in enumerate(batches):
                # ticks run ahead of the fleet by a window, a bundle at a time: the services' explicit
                # waits (the cloud on the telemetry a tick names, an edge on its references) keep the
                # run deterministic, and the clock is off the critical path
                if len(members_of) < len(batches) and len(ticks) < j + TICK_WINDOW:
                    first = len(ticks)
                    members, cloud_up, epoch = _members(rec, fleet, ids)  # one liveliness view per bundle
                    while len(ticks) < min(len(batches), first + TICK_BUNDLE):
                        seq = len(ticks)
                        s0, sn = batches[seq]
                        before = set(members_of[seq - 1]) if seq > 0 else set()
                        need = {u: seq - 1 for u in members if u in before}
                        ticks.append(protocol.Tick(seq=seq, step0=s0, n=sn, need_states=need, active=tuple(members),
                                                   cloud_up=cloud_up, cloud_epoch=epoch))
                        members_of.append(members)
                    if len(ticks) == len(batches):  # the stop tick goes with the last bundle: the last
                        # batch is done when the edges' final flight-log chunks say so
                        ticks.append(protocol.Tick(seq=len(batches), step0=scenario.steps, n=0, stop=True))
                        procs.stopping = True  # from here on a service exits 0 by itself
                    send_ticks(first)

                # the clock waits for a tick only when it must: to issue the next bundle, to apply a
                # fault, at the end, and once a bundle for the progress display; the ticks between
                # are confirmed by the next wait (progress is monotonic). Each wait is a wake-up of
                # this thread; with it and the progress key, the launcher's CPU during flock6
                # stepping fell from 450-860 to 250-290 us a batch.
                unconfirmed.append(j)
                issue_next = len(members_of) < len(batches) and len(ticks) < j + 1 + TICK_WINDOW
                fault_due = bool(faults) and faults[0].step <= k0 + n
                if not (issue_next or fault_due or j == len(batches) - 1 or j % TICK_BUNDLE == 0):
                    continue

                def done(j: int = j) -> bool:
                    if rec.cloud_done >= j:  # the cloud had every telemetry of tick j it waited for
                        return True
                    with rec.cond:
                        alive = set(rec.alive)
                    return all(rec.edge_done[u] >= j or protocol.uav_alive_key(fleet, u) not in alive
                               for u in members_of[j])

                waited = 0.0
                rec.wake_at = j
                while True:  # a lost tick (router restart) is re-sent; services answer a repeat
                    try:
                        recorder.wait(done, RESEND_S, procs, f"tick {j}")
                        break
                    except FleetError as exc:
                        if "timed out" not in str(exc) or waited >= STEP_TIMEOUT_S:
                            raise FleetError(f"{exc} (steps {k0}..{k0 + n - 1}, waited {waited:g} s)") from None
                        waited += RESEND_S
                        send_ticks(unconfirmed[0])
                rec.wake_at = -1
                confirmed, unconfirmed = unconfirmed, []
                if on_batch is not None:
                    for c in confirmed[:-1]:
                        recorder.steps_done = sum(batches[c])
                        on_batch(recorder.steps_done, recorder)
                recorder.steps_done = k0 + n
                while faults and faults[0].step <= k0 + n:
                    fault = faults.pop(0)
                    applied.append(apply_process_fault(procs, argv, hosts, fault, k0 + n))
                    if fault.action in ("restart", "resume"):
                        # in lockstep a restart takes no simulated time: wait until it is back
                        back = _tokens_of(fault.target, fleet, ids, rec)
                        recorder.wait(lambda back=back: back <= rec.alive, START_TIMEOUT_S, procs,
                                      f"{fault.target} to come back after {fault.action}")
                    if fault.target == "router" and fault.action == "restart":
                        send_ticks(j + 1)
                if on_batch is not None:
                    on_batch(k0 + n, recorder)
        procs.stopping = True
        if not realtime and applied:  # again, for a service (re)started after it went out
            transport.put(protocol.tick_key(fleet), ticks[-1].encode())
        steps = scenario.steps
        final_members, _, _ = _members(rec, fleet, ids)
        recorder.wait(lambda: all(u in rec.summaries for u in final_members), STEP_TIMEOUT_S, procs,
                      "the edges' summaries")
        # a death the run outlived is still an error: a killed process's token can vanish (its socket
        # closed) a moment before its exit status is there, and the rest of a short run may not wait
        procs.check()
        # the flight records: complete, or (after faults) as complete as they will get; a death seen
        # meanwhile is still an error (only the timeout is not)
        try:
            recorder.wait(lambda: rec.cloud_steps >= steps and all(rec.log_steps[u] >= steps for u in final_members),
                          1.0 if applied else STEP_TIMEOUT_S, procs, "the flight records")
        except FleetError as exc:
            if "timed out" not in str(exc):
                raise
        with rec.cond:
            short = {u: rec.log_steps[u] for u in final_members if rec.log_steps[u] < steps}
            cloud_short = rec.cloud_steps < steps
        if (short or cloud_short) and not applied:  # a fault-free run should have everything: say so
            log.warning("incomplete flight record: %s%s (their steps are NaN in the record)",
                        ", ".join(f"uav {u} logged {n}/{steps} steps" for u, n in short.items()),
                        f"{', ' if short else ''}cloud {rec.cloud_steps}/{steps} steps" if cloud_short else "")
        t_step = time.perf_counter() - t1
        with contextlib.suppress(FleetError):  # the links' counters come with the stop tick
            recorder.wait(lambda: len(rec.chaos_stats) >= 1 + len(ids) or applied, 1.0, procs, "chaos counters")
        alive_at_end = {p.name: p.popen.poll() is None or p.popen.returncode == 0 for p in _newest(procs)}
    finally:
        stop_viewer(procs)  # first, while the router still delivers what the view has yet to serve
        if recorder is not None:
            recorder.close()
        if transport is not None:
            transport.close()
        procs.stop_all()

    recorder.fill_modes()
    record = recorder.record
    sums = [recorder.summaries[u] for u in ids if u in recorder.summaries]
    raster_parts = [np.column_stack([s.raster_steps, np.full(len(s.raster_steps), s.uav), s.raster_neurons])
                    for s in sums if len(s.raster_steps)]
    raster = np.concatenate(raster_parts) if raster_parts else np.zeros((0, 3), dtype=np.int64)
    by_id = {s.uav: s for s in sums}
    return SimResult(
        record=record, counters=recorder.counters, raster=raster,
        neurons=[scenario.snn.neurons] * len(ids),
        weight_updates=[by_id[u].weight_updates if u in by_id else 0 for u in ids],
        snn_ops=[by_id[u].snn_ops if u in by_id else 0 for u in ids],
        ann_ops_per_step=[by_id[u].ann_ops_per_step if u in by_id else 0 for u in ids],
        saturated_dendrites=[saturated_fraction(by_id[u].stats.get("saturated_dendrite_steps", 0),
                                                by_id[u].stats.get("dendrite_steps", 0)) if u in by_id else None
                             for u in ids],
        timings={"startup_s": t_start, "stepping_s": t_step, "rejected": recorder.stats.rejected_total,
                 "edge_rejected": sum(s.rejected for s in sums), "process_faults": applied,
                 "alive_at_end": alive_at_end,
                 "chaos_stats": [recorder.chaos_stats[r].__dict__ | {"links": {k: dict(v) for k, v in
                                 recorder.chaos_stats[r].links.items()}, "faults": {k: dict(v) for k, v in
                                 recorder.chaos_stats[r].faults.items()}, "commands": list(
                                 recorder.chaos_stats[r].commands)} for r in sorted(recorder.chaos_stats)]},
    )


def _run_realtime(transport: ZenohTransport, rec: FleetRecorder, procs: ProcessGroup, argv: dict[str, list[str]],
                  hosts: dict[str, str], scenario: Scenario, fleet: str, faults: list[ProcessFault], speed: float,
                  on_batch: Callable[[int, FleetRecorder], None] | None) -> list[dict]:
    """Realtime: send the start signal, then watch the wall clock (progress, process faults) until
    every step's time has passed."""
    epoch = time.time() + 0.5
    transport.put(harness.start_key(fleet),
                  harness.RealtimeStart(epoch=epoch, speed=speed, steps=scenario.steps).encode())
    period = scenario.dt / speed
    applied: list[dict] = []
    while True:
        now_step = int((time.time() - epoch) / period)
        done = max(0, min(now_step, scenario.steps))
        rec.steps_done = done
        while faults and faults[0].step <= done:
            applied.append(apply_process_fault(procs, argv, hosts, faults.pop(0), done))
        procs.check()
        if on_batch is not None and done > 0:
            on_batch(done, rec)
        if now_step >= scenario.steps:
            return applied
        time.sleep(min(0.1, max(0.005, epoch + (now_step + 1) * period - time.time())))


def apply_process_fault(procs: ProcessGroup, argv: dict[str, list[str]], hosts: dict[str, str], fault: ProcessFault,
                        step: int) -> dict:
    """Apply one process fault now (to the process hosting the target); returns what was done."""
    name = hosts.get(fault.target)
    if name is None or name not in argv:
        raise FleetError(f"process fault on unknown target {fault.target!r} (known: {', '.join(sorted(hosts))})")
    proc = procs.get(name)
    alive = proc is not None and proc.popen.poll() is None
    if fault.target == "router" and fault.action in ("kill", "restart") and procs.recorder is not None:
        with procs.recorder.cond:
            procs.recorder.alive_before_router = set(procs.recorder.alive)
    # a process that died since the poll is gone at once when the zygote forked it (it reaps its
    # children; a Popen'd one stays a zombie until polled): the signal then finds no one
    if fault.action in ("kill", "restart") and alive:
        proc.planned_exit = True
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.popen.pid, signal.SIGKILL)
        proc.popen.wait(timeout=10)
    elif fault.action == "pause" and alive:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.popen.pid, signal.SIGSTOP)
    elif fault.action == "resume" and alive:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.popen.pid, signal.SIGCONT)
    elif fault.action not in ("kill", "pause", "resume", "restart"):
        raise FleetError(f"unknown process fault action {fault.action!r}")
    if fault.action == "restart":
        procs.start(name, argv[name])
    return {"step": step, "planned_step": fault.step, "action": fault.action, "target": fault.target,
            "t_s": time.time(), "was_alive": alive}
