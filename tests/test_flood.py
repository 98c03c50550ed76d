"""Garbage and hostile-message flood during a real fleet run (router + cloud + 6 edge processes).

The router here is a plain one (no access control: the "misconfigured router" case), so a rogue
client in this process can put anything anywhere. While a short flock6 runs, it floods every key
expression of the fleet with

- garbage bytes (random, truncated msgpack, wrong kinds) on ``uav/*/ref``, ``uav/*/state``,
  ``sim/tick``, ``sim/cloud/batch|progress``, ``sim/cloud/record``, ``sim/edge/*/log|summary``,
  ``sim/fate`` and ``scenario`` (plus queries on ``scenario``);
- well-formed but hostile references: NaN and huge ``u``, the wrong UAV for the key, unsigned,
  a forged MAC on a future step (the real attack: commanding a UAV), replays of references
  captured from the wire (old seq), a captured reference re-sent to another UAV's key;
- hostile telemetry: NaN / huge positions, wrong UAV, replays of old batches; replays of old
  manifests.

Checks: no process crashes; the run completes; every rejected reference is counted by the edge
(``rejected.mac`` / ``rejected.replay`` / ``rejected.uav`` / ...); and the flight (positions,
velocities, SNN outputs, spikes, references applied) is identical to the clean reference run.
"""

from __future__ import annotations

import faulthandler
import random
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common import auth, harness
from common import protocol as P
from common.clock import batch_plan
from common.scenario import load_builtin
from common.transport import ZenohTransport
from deploy.launcher.fleet import TICK_WINDOW, run_fleet
from deploy.launcher.sim import run_sim
from tests import helpers

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[1]
FLEET = "default"
MAX_MSGS = 20_000  # bounded flood (it also stops when the run's last batch is done)


@pytest.fixture(autouse=True)
def _watchdog():
    faulthandler.dump_traceback_later(55, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


@pytest.fixture
def router():
    with helpers.loopback_router() as endpoint:
        yield endpoint


def _with(payload: bytes, **fields) -> bytes:
    """``payload`` (a msgpack map) with ``fields`` replaced: well-formed framing, hostile content."""
    m = msgpack.unpackb(payload, strict_map_key=False)
    m.update(fields)
    return msgpack.packb(m, use_bin_type=True)


class Flood:
    """The rogue client: captures real traffic, then floods every key until stopped or MAX_MSGS."""

    def __init__(self, endpoint: str, n_uavs: int, seed: int = 7) -> None:
        self.t = ZenohTransport.connect([endpoint])
        self.n = n_uavs
        self.rng = random.Random(seed)
        self.refs: list[tuple[int, bytes]] = []
        self.states: list[tuple[int, bytes]] = []
        self.manifests: list[bytes] = []
        self.sent: dict[str, int] = {}
        self.state_msgs = np.zeros(n_uavs, dtype=np.int64)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self._lock = threading.Lock()
        self.t.subscribe(P.refs_wildcard(FLEET), lambda k, p: self._cap(self.refs, k, p))
        self.t.subscribe(P.states_wildcard(FLEET), lambda k, p: self._cap(self.states, k, p))
        self.t.subscribe(harness.manifest_key(FLEET), self._cap_manifest)

    def _cap_manifest(self, key: str, payload: bytes) -> None:
        if len(self.manifests) < 50:
            self.manifests.append(payload)

    def _cap(self, into: list, key: str, payload: bytes) -> None:
        with self._lock:
            if len(into) < 200 and P.uav_id_from_key(key):
                into.append((P.uav_id_from_key(key), payload))

    def put(self, what: str, key: str, payload: bytes) -> None:
        self.t.put(key, payload)
        self.sent[what] = self.sent.get(what, 0) + 1
        uav = P.uav_id_from_key(key)
        if uav is not None and 1 <= uav <= self.n and key.endswith("/state"):
            self.state_msgs[uav - 1] += 1

    def garbage(self) -> bytes:
        r = self.rng
        return r.choice([
            lambda: r.randbytes(r.randint(0, 200)),
            lambda: msgpack.packb({"v": 1, "k": r.choice(["ref", "state", "tick", "manifest", "fate"])}),
            lambda: msgpack.packb([1, 2, 3]),
            lambda: b"\x85\xa1v\x01",  # truncated map
            lambda: msgpack.packb({"v": 99, "k": "ref"}),
        ])()

    def _hostile_ref(self, uav: int) -> tuple[str, bytes]:
        r = self.rng
        real = P.Reference(uav=uav, step=10_000 + r.randint(0, 999), seq=10_000 + r.randint(0, 999),
                           u=np.array([5.0, -5.0, 5.0]))
        kind = r.choice(["nan", "huge", "wrong_uav", "unsigned", "forged_mac", "replay", "cross_uav"])
        if kind == "nan":
            return kind, _with(auth.sign(real, b"x" * 32).encode(), u=np.array([np.nan, 0, 0]).tobytes())
        if kind == "huge":
            return kind, _with(real.encode(), u=np.array([1e300, 0, 0]).tobytes())
        if kind == "wrong_uav":
            return kind, _with(real.encode(), uav=uav % self.n + 1)
        if kind == "unsigned":
            return kind, real.encode()
        if kind == "forged_mac":
            return kind, _with(real.encode(), mac=r.randbytes(auth.MAC_BYTES))
        with self._lock:
            own = [p for u, p in self.refs if u == uav]
            other = [p for u, p in self.refs if u != uav]
        if kind == "replay" and own:
            return kind, r.choice(own)
        if kind == "cross_uav" and other:
            return kind, r.choice(other)
        return "unsigned", real.encode()

    def _hostile_state(self, uav: int) -> tuple[str, bytes]:
        r = self.rng
        batch = P.StateBatch(uav=uav, seq=r.randint(0, 3), step0=0, n=1, p=np.zeros((2, 3)), v=np.zeros((2, 3)),
                             u_hat=np.zeros((1, 3)), spikes=np.zeros(1, dtype=np.int64))
        kind = r.choice(["nan", "huge", "wrong_uav", "old_replay"])
        if kind == "nan":
            return kind, _with(batch.encode(), p=np.full(6, np.nan).tobytes())
        if kind == "huge":
            return kind, _with(batch.encode(), vel=np.full(6, 1e200).tobytes())
        if kind == "wrong_uav":
            return kind, _with(batch.encode(), uav=uav % self.n + 1)
        with self._lock:
            old = [p for u, p in self.states[: max(0, len(self.states) - 4 * self.n)] if u == uav]
        return ("old_replay", r.choice(old)) if old else ("nan", _with(batch.encode(), p=np.full(6, np.nan).tobytes()))

    def _run(self) -> None:
        r = self.rng
        garbage_keys = [P.tick_key(FLEET), harness.manifest_key(FLEET), harness.progress_key(FLEET),
                        harness.edge_manifest_key(FLEET, 1),
                        harness.cloud_record_key(FLEET),
                        harness.flight_log_key(FLEET, 1), harness.edge_summary_key(FLEET, 2), harness.fate_key(FLEET),
                        P.scenario_key(FLEET), P.chaos_key(FLEET, "cmd")]
        i = 0
        while not self.stop.is_set() and i < MAX_MSGS:
            uav = r.randint(1, self.n)
            c = i % 6
            if c == 0:
                self.put("garbage/ref", P.ref_key(FLEET, uav), self.garbage())
            elif c == 1:
                self.put("garbage/state", P.state_key(FLEET, uav), self.garbage())
            elif c == 2:
                self.put("garbage/harness", r.choice(garbage_keys), self.garbage())
            elif c == 3:
                kind, payload = self._hostile_ref(uav)
                self.put(f"ref/{kind}", P.ref_key(FLEET, uav), payload)
            elif c == 4:
                kind, payload = self._hostile_state(uav)
                self.put(f"state/{kind}", P.state_key(FLEET, uav), payload)
            elif self.manifests and len(self.manifests) > 3 and r.random() < 0.5:
                key = r.choice([harness.manifest_key(FLEET), harness.progress_key(FLEET),
                                harness.edge_manifest_key(FLEET, uav)])
                self.put("manifest/old_replay", key, self.manifests[0])
            else:
                self.put("scenario/get", P.scenario_key(FLEET), self.garbage())
                if i % 60 == 5:
                    self.t.get(P.scenario_key(FLEET), timeout_s=0.5)
            i += 1
            if i % 20 == 0:
                time.sleep(0.0002)  # let the launcher's threads run too

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(10)
        self.t.close()


def test_flood_leaves_flight_identical_and_is_counted(router, tmp_path):
    sc = load_builtin("flock6").with_steps(240)  # ticks: 50 of one step, 38 of five, then the stop tick
    # the flood stops while the stop tick is surely not out: the clock sends ticks up to TICK_WINDOW
    # past the last one it saw done, so at step 100 (tick 60) at most up to tick 76, and the stop is
    # tick 88. Then the router drains its backlog to the edges, so every flood message is counted
    # before an edge sends its summary at the stop tick (stopping 20 steps before the end was too
    # late once the services ran up to 16 ticks ahead: a few messages came after the summaries)
    stop_at = 100
    assert len(batch_plan(sc.schedule, stop_at)) + TICK_WINDOW < len(batch_plan(sc.schedule, sc.steps))
    flood = Flood(router, sc.n_uavs)
    holder = {}

    def on_batch(done: int, recorder) -> None:
        holder["recorder"] = recorder
        if not holder.get("started"):
            holder["started"] = time.monotonic()
            flood.thread.start()
        if done >= stop_at and not flood.stop.is_set():
            flood.stop.set()
            flood.thread.join(10)
            holder["flood_s"] = time.monotonic() - holder["started"]
            time.sleep(1.0)

    try:
        result = run_fleet(sc, tmp_path, connect=router, on_batch=on_batch)
    finally:
        flood.close()
    clean = run_sim(sc)
    sent = sum(flood.sent.values())
    print(f"flood: {sent} messages {dict(sorted(flood.sent.items()))}")
    assert sent > 1000, flood.sent
    f, s = result.record, clean.record
    for name in ("edge_p", "edge_v", "u_hat", "twin_p", "twin_v", "u"):
        np.testing.assert_allclose(getattr(f, name), getattr(s, name), rtol=0, atol=1e-12, err_msg=name)
    assert np.array_equal(f.spikes, s.spikes) and np.array_equal(f.mode, s.mode)
    # control-link counters: references are counted from what the cloud sent (its record), so the
    # flood does not change them; telemetry = clean run + the part of the flood on those keys that
    # came before the recorder closed
    c, k = result.counters, clean.counters
    assert np.array_equal(c.ref_msgs, k.ref_msgs) and np.array_equal(c.ref_bytes, k.ref_bytes)
    assert (k.state_msgs <= c.state_msgs).all() and (c.state_msgs <= k.state_msgs + flood.state_msgs).all()
    # every hostile reference that reached an edge is rejected and counted there
    sums = holder["recorder"].summaries
    by_field: dict[str, int] = {}
    for summary in sums.values():
        for k, v in summary.stats.items():
            if k.startswith("rejected."):
                by_field[k] = by_field.get(k, 0) + v
    print(f"edge rejections by field: {by_field}")
    hostile_refs = sum(v for k, v in flood.sent.items() if k.startswith(("ref/", "garbage/ref")))
    ref_rejections = sum(v for k, v in by_field.items() if k in (
        "rejected.payload", "rejected.v", "rejected.k", "rejected.u", "rejected.uav", "rejected.mac",
        "rejected.replay", "rejected.seq", "rejected.step"))
    assert ref_rejections >= hostile_refs
    assert by_field.get("rejected.mac", 0) >= flood.sent.get("ref/forged_mac", 0) + flood.sent.get("ref/unsigned", 0)
    assert result.timings["edge_rejected"] >= hostile_refs
    # bounded logs: every rejection is counted (above), a few are logged in full, then one summary
    # line per interval; an edge's log grows by well under 2 KB a second of flood (it was one
    # line per rejected message: ~100 lines/s, 2.4 MB in 50 s)
    flood_s = holder["flood_s"]
    for i in range(1, sc.n_uavs + 1):
        size = (tmp_path / "logs" / f"edge{i}.log").stat().st_size
        assert size < 4096 + 2048 * flood_s, (i, size, flood_s)
