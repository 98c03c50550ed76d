"""ChaosTransport over a LocalBus (no network): drops, delays, fate notes, duplicates, corruption,
windows, replay, runtime commands and their acks, realtime release, counters."""

from __future__ import annotations

import time

import numpy as np
import pytest

from chaos import commands as C
from chaos.faults import ChaosError
from chaos.link import ChaosTransport
from chaos.plan import ChaosPlan
from common import harness as H
from common import protocol as P
from common.transport import LocalBus, Transport

FLEET = "default"


def ref(uav: int, step: int, seq: int | None = None) -> bytes:
    return P.Reference(uav=uav, step=step, seq=step if seq is None else seq, u=np.full(3, 0.01 * step)).encode()


def state(uav: int, seq: int, step0: int, n: int = 1) -> bytes:
    return P.StateBatch(uav=uav, seq=seq, step0=step0, n=n, p=np.zeros((n + 1, 3)), v=np.zeros((n + 1, 3)),
                        u_hat=np.zeros((n, 3)), spikes=np.zeros(n, dtype=np.int64)).encode()


def tick(seq: int, step0: int, n: int = 1, stop: bool = False) -> bytes:
    return P.Tick(seq=seq, step0=step0, n=n, stop=stop).encode()


class Wire:
    """Everything published on the bus, decoded to short tuples, in order."""

    def __init__(self, bus: LocalBus) -> None:
        self.log: list[tuple] = []
        self.raw: list[tuple[str, bytes]] = []
        bus.transport().subscribe(P.fleet_wildcard(FLEET), self)

    def __call__(self, key: str, payload: bytes) -> None:
        self.raw.append((key, payload))
        rel = key.split("/", 2)[2]
        if rel == "sim/fate":
            n = H.decode_fate(payload)
            self.log.append(("fate", n.kind, n.uav, n.seq, n.fate, n.release_step))
        elif rel.endswith("/ref"):
            try:
                r = P.decode_reference(payload)
                self.log.append(("ref", r.uav, r.step))
            except P.ProtocolError:
                self.log.append(("bad", rel))
        elif rel.endswith("/state"):
            b = P.decode_state(payload)
            self.log.append(("state", b.uav, b.seq))
        elif rel == "sim/tick":
            self.log.append(("tick", P.decode_tick(payload).step0))
        elif rel.startswith("chaos/ack/"):
            a = C.decode_ack(payload)
            self.log.append(("ack", a.id, a.role, a.ok, a.error, a.applied_from, a.late))
        elif rel.startswith("chaos/stats/"):
            self.log.append(("stats", C.decode_stats(payload).role))
        else:
            self.log.append(("other", rel))

    def of(self, kind: str) -> list[tuple]:
        return [x for x in self.log if x[0] == kind]


def setup(plan_text: str, role: str = "cloud", **kw) -> tuple[LocalBus, ChaosTransport, Wire]:
    bus = LocalBus()
    wire = Wire(bus)
    ct = ChaosTransport(bus.transport(), ChaosPlan.loads(plan_text), role, FLEET, **kw)
    return bus, ct, wire


def run_cloud(ct: ChaosTransport, steps: int, uavs: tuple[int, ...] = (1,), clock: Transport | None = None) -> None:
    """A lockstep cloud: a tick per step (from ``clock``, another handle), one reference per UAV per step."""
    for k in range(steps):
        (clock or ct).put(P.tick_key(FLEET), tick(k, k))
        for u in uavs:
            ct.put(P.ref_key(FLEET, u), ref(u, k))


# --------------------------------------------------------------------------- pass-through


def test_is_a_transport_and_passes_everything_else_untouched() -> None:
    bus, ct, wire = setup('[[faults]]\nkind = "partition"')
    assert isinstance(ct, Transport)
    ct.put(P.sim_key(FLEET, "cloud", "batch"), b"manifest")
    ct.put(P.ref_key(FLEET, 1), b"not msgpack")  # a control key whose payload does not decode
    ct.put("neurotwin/default/uav/1/other", b"x")
    assert [k for k, _ in wire.raw] == [P.sim_key(FLEET, "cloud", "batch"), P.ref_key(FLEET, 1),
                                        "neurotwin/default/uav/1/other"]
    assert wire.raw[1][1] == b"not msgpack"
    assert ct.counts("uav/1/ref") == {"sent": 1, "undecodable": 1, "delivered": 1}
    got = []
    tok = ct.declare_token(P.cloud_alive_key(FLEET))
    ct.watch_liveliness(P.cloud_alive_key(FLEET), lambda k, alive: got.append(alive))
    ct.declare_queryable(P.scenario_key(FLEET), lambda k: b"sc")
    assert ct.get(P.scenario_key(FLEET), 1.0) == b"sc"
    tok.undeclare()
    assert got == [True, False]


# --------------------------------------------------------------------------- drops and fate notes


def test_drop_publishes_a_fate_note_instead_of_the_message() -> None:
    bus, ct, wire = setup('seed = 3\n[[faults]]\nkind = "loss"\nrate = 0.5\nuav = 2')
    run_cloud(ct, 200, uavs=(1, 2))
    refs2 = [x[2] for x in wire.of("ref") if x[1] == 2]
    notes = wire.of("fate")
    assert all(x[1:3] == ("ref", 2) and x[4] == "dropped" and x[5] == -1 for x in notes)
    assert sorted(refs2 + [x[3] for x in notes]) == list(range(200))  # every seq: delivered or noted
    assert 70 < len(notes) < 130
    assert len([x for x in wire.of("ref") if x[1] == 1]) == 200  # the other link is untouched
    c = ct.counts("uav/2/ref")
    assert c["sent"] == 200 and c["dropped"] == len(notes) and c["delivered"] == len(refs2)


def test_fate_note_precedes_the_message_on_the_same_session() -> None:
    bus, ct, wire = setup('[[faults]]\nkind = "delay"\ndelay = 0\njitter = 0\n[[faults]]\nkind = "corrupt"\nrate = 1')
    ct.put(P.ref_key(FLEET, 1), ref(1, 0))
    assert wire.log == [("fate", "ref", 1, 0, "corrupted", -1), ("bad", "uav/1/ref")]


def test_same_seed_same_stream_is_replayed_exactly() -> None:
    text = ('seed = 9\n[[faults]]\nkind = "gilbert_elliott"\np_enter = 0.1\np_exit = 0.3\n'
            '[[faults]]\nkind = "delay"\ndelay = 2\njitter = 2\n[[faults]]\nkind = "duplicate"\nrate = 0.2')
    runs = []
    for seed in (9, 9, 10):
        bus, ct, wire = setup(text.replace("seed = 9", f"seed = {seed}"))
        run_cloud(ct, 300, uavs=(1, 2, 3))
        runs.append(wire.raw)
    assert runs[0] == runs[1] and runs[0] != runs[2]


# --------------------------------------------------------------------------- delays


def test_delay_is_released_at_the_release_step_by_the_clock() -> None:
    bus, ct, wire = setup('[[faults]]\nkind = "delay"\ndelay = 3\nuav = 1\nend = 2')
    clock = bus.transport()
    run_cloud(ct, 6, clock=clock)
    assert wire.log == [
        ("tick", 0), ("fate", "ref", 1, 0, "delayed", 3),
        ("tick", 1), ("fate", "ref", 1, 1, "delayed", 4),
        ("tick", 2), ("ref", 1, 2),
        ("tick", 3), ("ref", 1, 0), ("ref", 1, 3),  # released by tick 3, before the step-3 ref
        ("tick", 4), ("ref", 1, 1), ("ref", 1, 4),
        ("tick", 5), ("ref", 1, 5),
    ]
    assert ct.counts("uav/1/ref") == {"sent": 6, "delayed": 2, "delivered": 6}


def test_delayed_messages_wait_for_the_senders_own_steps_not_for_ticks_running_ahead() -> None:
    """Ticks run up to a window ahead of the services; a delayed ref is released only when the
    sender itself reaches its release step (so its arrival never depends on timing)."""
    bus, ct, wire = setup('[[faults]]\nkind = "delay"\ndelay = 5\nuav = 1\nend = 1')
    clock = bus.transport()
    for k in range(10):  # the whole window of ticks is out before the cloud steps
        clock.put(P.tick_key(FLEET), tick(k, k))
    ct.put(P.ref_key(FLEET, 1), ref(1, 0))
    assert not wire.of("ref")  # held: the cloud has not reached step 5 yet, whatever the ticks say
    for k in range(1, 7):
        ct.put(P.ref_key(FLEET, 1), ref(1, k))
    assert [x[2] for x in wire.of("ref")] == [1, 2, 3, 4, 0, 5, 6]


def test_delay_within_a_batch_is_released_by_the_senders_manifest() -> None:
    """Batches of 5 steps: a 2-step delay of the batch's first ref lands inside the same batch; it
    goes out when the cloud closes the batch (its manifest), after its fate note."""
    bus, ct, wire = setup('[[faults]]\nkind = "delay"\ndelay = 2')
    ct.put(P.tick_key(FLEET), tick(0, 0, n=5))
    ct.put(P.ref_key(FLEET, 1), ref(1, 0))
    assert wire.log[1:] == [("fate", "ref", 1, 0, "delayed", 2)]
    ct.put(H.manifest_key(FLEET), H.CloudManifest(tick_seq=0, step0=0, n=5, ref_steps={1: [0]}).encode())
    assert wire.of("ref") == [("ref", 1, 0)]


def test_state_delay_uses_the_batch_last_step_and_stop_tick_flushes() -> None:
    bus, ct, wire = setup('[[faults]]\nkind = "delay"\ndelay = 50\ndirection = "from_uav"', role="edge1")
    clock = bus.transport()
    clock.put(P.tick_key(FLEET), tick(0, 0, n=5))
    ct.put(P.state_key(FLEET, 1), state(1, 0, step0=4))  # telemetry of steps 0..4: its step is 4
    clock.put(P.tick_key(FLEET), tick(1, 5, n=5))
    assert wire.of("fate") == [("fate", "state", 1, 0, "delayed", 54)] and not wire.of("state")
    clock.put(P.tick_key(FLEET), tick(2, 10, n=0, stop=True))
    assert wire.of("state") == [("state", 1, 0)]
    assert wire.log[-1] == ("stats", "edge1")


def test_reorder_lets_later_messages_overtake() -> None:
    bus, ct, wire = setup('seed = 4\n[[faults]]\nkind = "reorder"\nrate = 0.3\ngap = 2')
    clock = bus.transport()
    run_cloud(ct, 100, clock=clock)
    clock.put(P.tick_key(FLEET), tick(100, 100, n=0, stop=True))
    order = [x[2] for x in wire.of("ref")]
    assert sorted(order) == list(range(100)) and order != sorted(order)
    assert ct.counts("uav/1/ref")["reordered"] == len(wire.of("fate"))


def test_duplicates_are_sent_back_to_back_without_a_note() -> None:
    bus, ct, wire = setup('[[faults]]\nkind = "duplicate"\nrate = 1\ncopies = 2\nstart = 1\nend = 2')
    run_cloud(ct, 3)
    assert wire.of("ref") == [("ref", 1, 0), ("ref", 1, 1), ("ref", 1, 1), ("ref", 1, 1), ("ref", 1, 2)]
    assert not wire.of("fate")
    assert ct.counts("uav/1/ref") == {"sent": 3, "duplicated": 2, "delivered": 5}


def test_corruption_is_rejected_by_the_receiver_and_counted() -> None:
    bus, ct, wire = setup('[[faults]]\nkind = "corrupt"\nrate = 0.3\nnbytes = 2')
    stats = P.DecodeStats()
    bus.transport().subscribe(P.refs_wildcard(FLEET), lambda k, p: stats.decode(P.decode_reference, p))
    run_cloud(ct, 300)
    corrupted = ct.counts("uav/1/ref")["corrupted"]
    assert 50 < corrupted < 130
    assert stats.rejected_total == corrupted and stats.accepted == 300 - corrupted
    assert len([x for x in wire.of("fate") if x[4] == "corrupted"]) == corrupted


# --------------------------------------------------------------------------- windows and targets


def test_partition_of_a_uav_set_starts_and_ends_on_time_both_ways() -> None:
    text = '[[faults]]\nkind = "partition"\nuavs = [2, 3]\nstart = 10\nend = 20'
    bus, cloud, wire = setup(text)
    edge2 = ChaosTransport(bus.transport(), ChaosPlan.loads(text), "edge2", FLEET)
    edge1 = ChaosTransport(bus.transport(), ChaosPlan.loads(text), "edge1", FLEET)
    for k in range(30):
        for u in (1, 2, 3):
            cloud.put(P.ref_key(FLEET, u), ref(u, k))
        edge1.put(P.state_key(FLEET, 1), state(1, k, k))
        edge2.put(P.state_key(FLEET, 2), state(2, k, k))
    dropped = {(x[1], x[2], x[3]) for x in wire.of("fate")}
    assert dropped == {("ref", u, k) for u in (2, 3) for k in range(10, 20)} | {("state", 2, k) for k in range(10, 20)}
    assert len(wire.of("state")) == 50


def test_one_way_partition_and_key_target() -> None:
    bus, ct, wire = setup('[[faults]]\nkind = "partition"\nuav = 1\ndirection = "from_uav"\n'
                          '[[faults]]\nkind = "partition"\nkey = "uav/2/ref"')
    run_cloud(ct, 5, uavs=(1, 2, 3))
    assert {x[1] for x in wire.of("ref")} == {1, 3}
    assert ct.counts("uav/1/ref").get("dropped", 0) == 0 and ct.counts("uav/2/ref")["dropped"] == 5


def test_plan_in_seconds_is_converted_with_dt() -> None:
    text = 'units = "seconds"\n[[faults]]\nkind = "partition"\nstart = 0.05\nend = 0.1'
    bus, ct, wire = setup(text, dt=0.01)
    run_cloud(ct, 12)
    assert [x[3] for x in wire.of("fate")] == [5, 6, 7, 8, 9]
    with pytest.raises(ChaosError, match="dt"):
        ChaosTransport(LocalBus().transport(), ChaosPlan.loads(text), "cloud")


# --------------------------------------------------------------------------- runtime commands


def command(bus: LocalBus, cmd: C.ChaosCommand) -> None:
    bus.transport().put(C.cmd_key(FLEET), cmd.encode())


def test_inject_and_clear_commands_apply_from_their_step_and_are_acked() -> None:
    bus, ct, wire = setup("")
    edge = ChaosTransport(bus.transport(), None, "edge1", FLEET)
    run_cloud(ct, 10)
    command(bus, C.ChaosCommand(id="cut", op="inject", fault={"kind": "partition", "uav": 1, "duration": 100},
                                from_step=20))
    assert sorted(wire.of("ack")) == [("ack", "cut", "cloud", True, "", 20, False),
                                      ("ack", "cut", "edge1", True, "", 20, False)]
    for k in range(10, 30):
        ct.put(P.tick_key(FLEET), tick(k, k))
        ct.put(P.ref_key(FLEET, 1), ref(1, k))
    command(bus, C.ChaosCommand(id="heal", op="clear", from_step=25))
    for k in range(30, 40):
        ct.put(P.tick_key(FLEET), tick(k, k))
        ct.put(P.ref_key(FLEET, 1), ref(1, k))
    assert [x[3] for x in wire.of("fate")] == list(range(20, 30))  # 25..29 were already sent: late clear
    assert wire.of("ack")[-2][1:] == ("heal", "cloud", True, "", 25, True)
    assert ct.faults[0].window.end == 25
    assert ct.stats().commands == ("cut", "heal")
    edge.close()


def test_bad_command_is_refused_with_the_field_named() -> None:
    bus, ct, wire = setup("")
    command(bus, C.ChaosCommand(id="bad", op="inject", fault={"kind": "loss", "rate": 3}))
    command(bus, C.ChaosCommand(id="who", op="clear", ids=("nope",)))
    bus.transport().put(C.cmd_key(FLEET), b"garbage")  # not even a command: logged, not acked
    acks = wire.of("ack")
    assert acks[0][:4] == ("ack", "bad", "cloud", False) and "fault.rate" in acks[0][4]
    assert acks[1][:4] == ("ack", "who", "cloud", False) and "nope" in acks[1][4]
    assert len(acks) == 2


def test_command_roles_select_links_and_seconds_need_dt() -> None:
    bus, ct, wire = setup("")
    command(bus, C.ChaosCommand(id="x", op="inject", fault={"kind": "loss", "rate": 1}, roles=("edge3",)))
    assert not wire.of("ack") and not ct.faults
    command(bus, C.ChaosCommand(id="y", op="inject", fault={"kind": "loss", "rate": 1, "duration": 1.0},
                                units="seconds"))
    assert not wire.of("ack")[0][3] and "dt" in wire.of("ack")[0][4]


def test_command_message_validation() -> None:
    cmd = C.ChaosCommand(id="a", op="inject", fault={"kind": "delay", "delay": 3, "uavs": [1, 2]}, from_step=7)
    assert C.decode_command(cmd.encode()) == cmd
    with pytest.raises(P.ProtocolError) as e:
        C.ChaosCommand(id="a", op="inject")
    assert e.value.field == "fault"
    with pytest.raises(P.ProtocolError) as e:
        C.ChaosCommand(id="a", op="explode")
    assert e.value.field == "op"
    with pytest.raises(P.ProtocolError) as e:
        C.ChaosCommand(id="a", op="inject", fault={"kind": {"nested": 1}})
    assert e.value.field == "fault.kind"
    stats = C.ChaosStats(role="cloud", links={"uav/1/ref": {"sent": 3}}, faults={}, commands=("a",))
    assert C.decode_stats(stats.encode()) == stats
    merged = C.merge_stats([stats, C.ChaosStats(role="edge1", links={"uav/1/ref": {"sent": 2, "dropped": 1}})])
    assert merged["links"]["uav/1/ref"] == {"sent": 5, "dropped": 1} and merged["totals"]["sent"] == 5


# --------------------------------------------------------------------------- realtime, close


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_realtime_delays_in_seconds_without_fate_notes() -> None:
    clock = FakeClock()
    text = 'units = "seconds"\n[[faults]]\nkind = "delay"\ndelay = 0.5\nstart = 1.0\nend = 2.0'
    bus, ct, wire = setup(text, mode="realtime", clock=clock)
    try:
        ct.put(P.ref_key(FLEET, 1), ref(1, 0))  # t = 0 s: before the window
        clock.t += 1.2
        ct.put(P.ref_key(FLEET, 1), ref(1, 1))  # t = 1.2 s: held 0.5 s
        time.sleep(0.15)
        assert wire.of("ref") == [("ref", 1, 0)]
        clock.t += 0.6
        deadline = time.monotonic() + 2
        while len(wire.of("ref")) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert wire.of("ref") == [("ref", 1, 0), ("ref", 1, 1)] and not wire.of("fate")
    finally:
        ct.close()


def test_realtime_windows_count_from_the_runs_start_not_the_process_start() -> None:
    # a process started 20 s into a run at speed 2 (a restart): its plan's partition [30, 40) is
    # in simulated seconds since the run's start signal, not since the process came up
    clock = FakeClock()
    bus, ct, wire = setup('units = "seconds"\n[[faults]]\nkind = "partition"\nstart = 30.0\nend = 40.0',
                          mode="realtime", clock=clock)
    try:
        bus.transport().put(H.start_key(FLEET), H.RealtimeStart(epoch=clock.t - 10.0, speed=2.0,
                                                        steps=10_000).encode())
        assert ct.now() == 20.0
        ct.put(P.ref_key(FLEET, 1), ref(1, 0))  # simulated 20 s: before the window
        clock.t += 6.0
        ct.put(P.ref_key(FLEET, 1), ref(1, 1))  # 32 s: cut
        clock.t += 5.0
        ct.put(P.ref_key(FLEET, 1), ref(1, 2))  # 42 s: healed
        assert wire.of("ref") == [("ref", 1, 0), ("ref", 1, 2)] and ct.counts("uav/1/ref")["dropped"] == 1
    finally:
        ct.close()


def test_counters_go_out_before_the_senders_progress_and_a_resend_is_counted_once() -> None:
    # a kill right after the cloud's progress put can take nothing the recorder has: the link's
    # counters (cumulative, numbered) are on the wire before that put
    bus, ct, wire = setup('[[faults]]\nid = "cut"\nkind = "partition"\nuav = 1')
    ct.put(P.ref_key(FLEET, 1), ref(1, 0))
    ct.put(P.ref_key(FLEET, 2), ref(2, 0))
    progress = H.CloudManifest(tick_seq=0, step0=0, n=1, ref_steps={}).encode()
    ct.put(H.progress_key(FLEET), progress)
    assert [x[0] for x in wire.log] == ["fate", "ref", "stats", "other"]
    first = C.decode_stats(wire.raw[2][1])
    assert first.seq == 1 and first.incarnation and first.faults == {"cut": {"seen": 1, "dropped": 1}}
    ct.put(H.progress_key(FLEET), progress)  # nothing new: no report
    assert [x[0] for x in wire.log].count("stats") == 1
    ct.put(P.ref_key(FLEET, 2), ref(2, 0))  # the same reference again (a re-sent tick): decided before
    ct.put(P.ref_key(FLEET, 1), ref(1, 0))  # dropped again, not counted again
    ct.put(H.progress_key(FLEET), progress)
    second = C.decode_stats(wire.raw[-2][1])
    assert second.seq == 2 and second.incarnation == first.incarnation
    assert second.links["uav/2/ref"] == {"sent": 1, "delivered": 2, "resent": 1}
    assert second.links["uav/1/ref"] == {"sent": 1, "dropped": 1, "resent": 1}
    assert second.faults == {"cut": {"seen": 1, "dropped": 1}}


def test_close_publishes_stats_and_counts_what_was_still_held() -> None:
    bus, ct, wire = setup('[[faults]]\nkind = "delay"\ndelay = 100')
    run_cloud(ct, 3)
    ct.close()
    ct.close()
    assert wire.of("stats") == [("stats", "cloud")]
    assert ct.counts("uav/1/ref")["expired"] == 3


def test_bad_role_or_mode() -> None:
    with pytest.raises(ChaosError) as e:
        ChaosTransport(LocalBus().transport(), None, "edge:3")
    assert e.value.field == "role"
    with pytest.raises(ChaosError) as e:
        ChaosTransport(LocalBus().transport(), None, "cloud", mode="warp")
    assert e.value.field == "mode"
