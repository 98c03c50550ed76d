"""docs/wire.md is enough to talk to a fleet: a plain Zenoh client records one real message of every
kind a fault-free lockstep run sends (``fate``, ``rt_start``, ``chaos_cmd`` and ``chaos_ack`` need
chaos faults, a realtime run or a command), its liveliness tokens and the scenario queryable's answer, and the
`decode_*` functions below read them with nothing but `msgpack`, `struct` and the spec; a
reference's MAC is checked by the spec's recipe with `hmac`/`hashlib`.

Integration: a real router and fleet on loopback (a short run). The fleet is started with the
project's launcher; the decoding code imports no project module."""

from __future__ import annotations

import hashlib
import hmac
import struct
import threading
import time
import tomllib

import msgpack
import pytest
import zenoh

pytestmark = pytest.mark.integration

FLEET = "wirespec"
PREFIX = f"neurotwin/{FLEET}/"
MAX_ABS = 1e6
MODES = ("track", "hold", "failsafe")

# --------------------------------------------------------------------------- decoding by the spec only


def _map(payload: bytes, kind: str, required: set[str], optional: set[str] = frozenset()) -> dict:
    assert len(payload) <= 1 << 20
    m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    assert isinstance(m, dict) and m["v"] == 1 and type(m["v"]) is int and m["k"] == kind
    assert required <= m.keys() - {"v", "k"} <= required | optional, sorted(m)
    return m


def _int(x, lo: int = 0, hi: int = 2**62) -> int:
    assert type(x) is int and lo <= x <= hi, x
    return x


def _str(x, allowed=None) -> str:
    assert isinstance(x, str) and 1 <= len(x) <= 64 and (allowed is None or x in allowed), x
    return x


def _f8(b: bytes, *shape: int) -> list[float]:
    count = 1
    for s in shape:
        count *= s
    assert isinstance(b, bytes) and len(b) == 8 * count, (len(b), shape)
    xs = list(struct.unpack(f"<{count}d", b))
    assert all(-MAX_ABS <= x <= MAX_ABS for x in xs)  # finite and bounded (NaN fails too)
    return xs


def _i4(b: bytes, count: int | None = None) -> list[int]:
    assert isinstance(b, bytes) and len(b) % 4 == 0 and (count is None or len(b) == 4 * count)
    return list(struct.unpack(f"<{len(b) // 4}i", b))


def _u1(b: bytes, count: int) -> list[int]:
    assert isinstance(b, bytes) and len(b) == count
    return list(b)


def decode_ref(payload: bytes, uav: int) -> dict:
    m = _map(payload, "ref", {"uav", "step", "seq", "u", "sender"}, {"twin", "mac"})
    assert _int(m["uav"], 1, 10**6) == uav
    _int(m["step"]), _int(m["seq"]), _str(m["sender"])
    m["u"] = _f8(m["u"], 3)
    if "twin" in m:
        m["twin"] = _f8(m["twin"], 6)
    return m


def decode_state(payload: bytes, uav: int | None = None) -> dict:
    m = _map(payload, "state", {"uav", "seq", "step0", "n", "p", "vel", "u_hat", "spikes", "weight_updates",
                                "mode", "ref_seq", "rejected"})
    assert uav is None or m["uav"] == uav
    n = _int(m["n"], 1, 100_000)
    _int(m["seq"]), _int(m["step0"]), _int(m["weight_updates"]), _int(m["ref_seq"], -1), _int(m["rejected"])
    _str(m["mode"], MODES)
    m["p"], m["vel"] = _f8(m["p"], n + 1, 3), _f8(m["vel"], n + 1, 3)
    m["u_hat"] = _f8(m["u_hat"], n, 3)
    m["spikes"] = _i4(m["spikes"], n)
    assert min(m["spikes"]) >= 0
    return m


def decode_tick_map(m: dict) -> dict:
    assert m["v"] == 1 and m["k"] == "tick"
    assert {"seq", "step0", "n", "need_refs", "need_states", "stop"} <= m.keys() <= {
        "v", "k", "seq", "step0", "n", "need_refs", "need_states", "stop", "active", "cloud_up", "cloud_epoch"}
    _int(m["seq"]), _int(m["step0"]), _int(m["n"], 0, 100_000)
    for need in (m["need_refs"], m["need_states"]):
        assert isinstance(need, dict) and all(_int(k, 1, 10**6) and _int(s, -1) >= -1 for k, s in need.items())
    assert type(m["stop"]) is bool and type(m.get("cloud_up", True)) is bool
    active = m.get("active", [])
    assert active == sorted(set(active)) and all(_int(u, 1, 10**6) for u in active)
    _int(m.get("cloud_epoch", 0))
    return m


def decode_ticks(payload: bytes) -> list[dict]:
    m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    if m["k"] == "tick":
        return [decode_tick_map(_map(payload, "tick", {"seq", "step0", "n", "need_refs", "need_states", "stop"},
                                     {"active", "cloud_up", "cloud_epoch"}))]
    m = _map(payload, "ticks", {"ticks"})
    ticks = [decode_tick_map(t) for t in m["ticks"]]
    assert 1 <= len(ticks) <= 64 and [t["seq"] for t in ticks] == list(range(ticks[0]["seq"], ticks[-1]["seq"] + 1))
    assert not any(t["stop"] for t in ticks[:-1])
    return ticks


def decode_manifest(payload: bytes) -> dict:
    m = _map(payload, "manifest", {"tick_seq", "step0", "n", "ref_steps"})
    _int(m["tick_seq"]), _int(m["step0"]), _int(m["n"], 0, 10_000)
    assert all(_int(u, 1, 10**6) and all(_int(s) >= 0 for s in steps) for u, steps in m["ref_steps"].items())
    return m


def decode_cloud_record(payload: bytes) -> dict:
    m = _map(payload, "cloud_record", {"tick_seq", "step0", "n", "uavs", "u", "targets", "twin_p", "twin_v", "sent",
                                       "ref_bytes"})
    n, uavs = _int(m["n"], 0, 10_000), _int(m["uavs"], 1, 10**6)
    m["u"], m["targets"] = _f8(m["u"], n, uavs, 3), _f8(m["targets"], n, uavs, 3)
    m["twin_p"], m["twin_v"] = _f8(m["twin_p"], n + 1, uavs, 3), _f8(m["twin_v"], n + 1, uavs, 3)
    m["sent"] = _u1(m["sent"], n * uavs)
    m["ref_bytes"] = _i4(m["ref_bytes"], n * uavs)
    assert set(m["sent"]) <= {0, 1} and all((b > 0) == bool(s) for b, s in zip(m["ref_bytes"], m["sent"], strict=True))
    return m


def decode_edge_log(payload: bytes, uav: int) -> dict:
    m = _map(payload, "edge_log", {"batch", "modes", "tick_seq", "tele_msgs", "tele_bytes"})
    m["batch"] = decode_state(m["batch"], uav)
    m["modes"] = _u1(m["modes"], m["batch"]["n"])
    assert set(m["modes"]) <= {0, 1, 2}
    _int(m["tick_seq"], -1), _int(m["tele_msgs"]), _int(m["tele_bytes"])
    return m


def decode_edge_summary(payload: bytes, uav: int) -> dict:
    m = _map(payload, "edge_summary", {"uav", "neurons", "spikes", "weight_updates", "snn_ops", "ann_ops_per_step",
                                       "rejected", "raster_steps", "raster_neurons", "stats"})
    assert m["uav"] == uav and _int(m["neurons"], 1)
    for f in ("spikes", "weight_updates", "snn_ops", "ann_ops_per_step", "rejected"):
        _int(m[f])
    m["raster_steps"], m["raster_neurons"] = _i4(m["raster_steps"]), _i4(m["raster_neurons"])
    assert len(m["raster_steps"]) == len(m["raster_neurons"]) == m["spikes"]
    assert all(isinstance(k, str) and _int(v) >= 0 for k, v in m["stats"].items())
    return m


def decode_chaos_stats(payload: bytes) -> dict:
    m = _map(payload, "chaos_stats", {"role", "links", "faults", "commands"})
    _str(m["role"])
    for counters in (m["links"], m["faults"]):
        assert all(_str(k) and all(_str(c) and _int(v) >= 0 for c, v in cs.items()) for k, cs in counters.items())
    assert isinstance(m["commands"], list)
    return m


def mac_by_the_spec(payload: bytes, key: bytes) -> tuple[bytes, bytes]:
    """(the mac field, the MAC recomputed): the map without ``mac``, re-packed in its order."""
    m = msgpack.unpackb(payload, raw=False)
    mac = m.pop("mac")
    unsigned = msgpack.packb(m, use_bin_type=True)
    return mac, hmac.new(key, b"neurotwin/ref/v1\x00" + unsigned, hashlib.sha256).digest()[:16]


# --------------------------------------------------------------------------- a real fleet, a plain client


def _uav(key: str) -> int:
    """The ``<id>`` of ``uav/<id>/...`` or ``sim/edge/<id>/...``."""
    parts = key[len(PREFIX):].split("/")
    return int(parts[1] if parts[0] == "uav" else parts[2])


def _kind_of(key: str) -> str:
    """The key's role in the spec's key table (``uav/<id>/ref`` -> ``uav/*/ref``)."""
    parts = key[len(PREFIX):].split("/")
    if parts[0] == "uav" or parts[:2] == ["sim", "edge"]:
        parts[1 if parts[0] == "uav" else 2] = "*"
    return "/".join(parts)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from common.scenario import load_builtin
    from common.transport import free_loopback_port
    from deploy.launcher.fleet import run_fleet
    from tests.helpers import start_router, stop_process

    run_dir = tmp_path_factory.mktemp("wire")
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = start_router("--listen", endpoint)
    first: dict[str, tuple[str, bytes]] = {}  # spec key -> (key, payload) of its first message
    tokens: set[str] = set()
    lock = threading.Lock()
    scenario_reply: list[bytes] = []
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", f'["{endpoint}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    try:
        def on_sample(sample) -> None:
            key = str(sample.key_expr)
            with lock:
                first.setdefault(_kind_of(key), (key, sample.payload.to_bytes()))

        def on_token(sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                with lock:
                    tokens.add(str(sample.key_expr))

        sub = session.declare_subscriber(PREFIX + "**", on_sample)
        live = session.liveliness().declare_subscriber(PREFIX + "**", on_token, history=True)

        def on_batch(done: int, _rec) -> None:
            if not scenario_reply:  # mid-run, while the cloud serves its queryable
                for reply in session.get(PREFIX + "scenario", timeout=5.0):
                    if reply.ok is not None:
                        scenario_reply.append(reply.ok.payload.to_bytes())

        sc = load_builtin("flock6").with_steps(30)
        run_fleet(sc, run_dir, connect=endpoint, fleet=FLEET, on_batch=on_batch)
        time.sleep(0.2)  # the last samples in flight to this client
        sub.undeclare()
        live.undeclare()
    finally:
        session.close()
        stop_process(router)
    key = bytes.fromhex((run_dir / "fleet.key").read_text().strip())
    return first, tokens, scenario_reply, key, sc


def test_every_lockstep_kind_decodes_by_the_spec(recorded):
    first, _, _, _, sc = recorded
    assert set(first) >= {"uav/*/ref", "uav/*/state", "sim/tick", "sim/cloud/batch", "sim/cloud/progress",
                          "sim/cloud/record", "sim/edge/*/log", "sim/edge/*/summary", "chaos/stats/cloud"}
    kinds = {msgpack.unpackb(p, raw=False, strict_map_key=False)["k"] for _, p in first.values()}
    assert kinds >= {"ref", "state", "ticks", "manifest", "cloud_record", "edge_log", "edge_summary", "chaos_stats"}
    assert kinds <= {"ref", "state", "ticks", "manifest", "cloud_record", "edge_log", "edge_summary", "chaos_stats",
                     "ack"}  # an edge acks when the cloud's token goes (the cloud may exit first at the end)
    if "sim/edge/*/ack" in first:
        key, payload = first["sim/edge/*/ack"]
        ack = _map(payload, "ack", {"name", "tick_seq"})
        assert ack["name"] == f"edge-{_uav(key)}" and _int(ack["tick_seq"]) >= 0
    key, payload = first["uav/*/ref"]
    ref = decode_ref(payload, _uav(key))
    assert ref["sender"] == "cloud" and len(ref["mac"]) == 16
    key, payload = first["uav/*/state"]
    state = decode_state(payload, _uav(key))
    assert state["n"] == 1 and 1 <= state["uav"] <= sc.n_uavs
    ticks = decode_ticks(first["sim/tick"][1])
    assert ticks[0]["seq"] == 0 and ticks[0]["step0"] == 0 and ticks[0]["need_states"] == {}
    assert ticks[0]["active"] == list(range(1, sc.n_uavs + 1))
    for spec_key in ("sim/edge/*/batch", "sim/cloud/batch", "sim/cloud/progress"):
        if spec_key in first:  # an edge's own manifest: only when it gets no reference at step0 (fixed schedule)
            decode_manifest(first[spec_key][1])
    record = decode_cloud_record(first["sim/cloud/record"][1])
    assert record["uavs"] == sc.n_uavs and record["step0"] == 0
    key, payload = first["sim/edge/*/log"]
    log = decode_edge_log(payload, _uav(key))
    assert log["batch"]["step0"] == 0
    key, payload = first["sim/edge/*/summary"]
    assert decode_edge_summary(payload, _uav(key))["neurons"] == sc.snn.neurons
    stats = decode_chaos_stats(first["chaos/stats/cloud"][1])
    assert stats["role"] == "cloud"


def test_a_reference_mac_checks_by_the_spec_recipe(recorded):
    first, _, _, key, _ = recorded
    payload = first["uav/*/ref"][1]
    mac, recomputed = mac_by_the_spec(payload, key)
    assert hmac.compare_digest(mac, recomputed)
    forged = msgpack.unpackb(payload, raw=False)
    forged["uav"] += 1  # the MAC covers every field
    mac, recomputed = mac_by_the_spec(msgpack.packb(forged, use_bin_type=True), key)
    assert not hmac.compare_digest(mac, recomputed)


def test_liveliness_tokens_and_the_scenario_queryable(recorded):
    _, tokens, scenario_reply, _, sc = recorded
    assert tokens == {PREFIX + "cloud/alive"} | {f"{PREFIX}uav/{i}/alive" for i in range(1, sc.n_uavs + 1)}
    assert len(scenario_reply) == 1
    doc = tomllib.loads(scenario_reply[0].decode("utf-8"))  # the scenario TOML, shortened run included
    assert doc["name"] == sc.name and doc["n_uavs"] == sc.n_uavs
    assert round(doc["duration_s"] / doc["dt"]) == sc.steps
