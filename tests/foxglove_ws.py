"""A minimal client of the Foxglove WebSocket protocol for the tests (no Foxglove code): connect
with the protocol's subprotocol, read ``serverInfo`` and ``advertise``, ``subscribe`` to channels,
and read binary ``messageData`` frames (opcode 1: subscription id u32, log time u64, payload)."""

from __future__ import annotations

import json
import struct
import time
from typing import Any

import websocket  # websocket-client

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


class FoxgloveClient:
    def __init__(self, url: str, timeout_s: float = 10.0):
        self.ws = websocket.create_connection(url, subprotocols=SUBPROTOCOLS, timeout=timeout_s)
        self.subprotocol = self.ws.getsubprotocol()
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[int, dict[str, Any]] = {}  # channel id -> advertised channel
        self.subs: dict[int, int] = {}  # subscription id -> channel id
        self.next_sub = 1
        self.closed = False  # the server closed the connection

    def _read(self, timeout_s: float) -> tuple[str, Any] | None:
        self.ws.settimeout(timeout_s)
        if self.closed:
            return None
        try:
            opcode, data = self.ws.recv_data()
        except websocket.WebSocketTimeoutException:
            return None
        except (websocket.WebSocketConnectionClosedException, OSError):
            self.closed = True
            return None
        if opcode == websocket.ABNF.OPCODE_CLOSE:
            self.closed = True
            return None
        if opcode == websocket.ABNF.OPCODE_TEXT:
            msg = json.loads(data)
            if msg.get("op") == "serverInfo":
                self.server_info = msg
            elif msg.get("op") == "advertise":
                self.channels.update({c["id"]: c for c in msg["channels"]})
            elif msg.get("op") == "unadvertise":
                for cid in msg["channelIds"]:
                    self.channels.pop(cid, None)
            return "text", msg
        return "binary", bytes(data)

    def wait_channels(self, topics: set[str], timeout_s: float = 10.0) -> dict[str, dict[str, Any]]:
        """Read until every topic is advertised; topic -> channel."""
        deadline = time.monotonic() + timeout_s
        while not topics <= {c["topic"] for c in self.channels.values()}:
            if time.monotonic() > deadline:
                raise AssertionError(f"not advertised within {timeout_s} s: "
                                     f"{sorted(topics - {c['topic'] for c in self.channels.values()})}")
            self._read(max(0.05, deadline - time.monotonic()))
        return {c["topic"]: c for c in self.channels.values()}

    def subscribe(self, *topics: str) -> dict[int, str]:
        by_topic = {c["topic"]: cid for cid, c in self.channels.items()}
        subs = []
        for t in topics:
            sid, self.next_sub = self.next_sub, self.next_sub + 1
            self.subs[sid] = by_topic[t]
            subs.append({"id": sid, "channelId": by_topic[t]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        return {s["id"]: t for s, t in zip(subs, topics, strict=True)}

    def messages(self, want: int, timeout_s: float) -> list[tuple[str, int, bytes]]:
        """Up to ``want`` messageData frames as (topic, log time ns, payload), within ``timeout_s``."""
        out = []
        deadline = time.monotonic() + timeout_s
        while len(out) < want and time.monotonic() < deadline and not self.closed:
            got = self._read(max(0.05, deadline - time.monotonic()))
            if got is None or got[0] != "binary" or not got[1] or got[1][0] != 1:
                continue
            data = got[1]
            sid, log_time = struct.unpack_from("<IQ", data, 1)
            cid = self.subs.get(sid)
            if cid is not None and cid in self.channels:
                out.append((self.channels[cid]["topic"], log_time, data[13:]))
        return out

    def close(self) -> None:
        self.ws.close()


def check_against_schema(value: Any, schema: dict[str, Any], path: str = "$") -> None:
    """Assert ``value`` matches a JSON schema of the kinds the channels use (object / array / number /
    integer / boolean / string, with properties, items, minimum, maximum)."""
    kind = schema.get("type")
    if kind == "object":
        assert isinstance(value, dict), f"{path}: not an object"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                check_against_schema(value[key], sub, f"{path}.{key}")
    elif kind == "array":
        assert isinstance(value, list), f"{path}: not an array"
        for i, item in enumerate(value):
            check_against_schema(item, schema.get("items", {}), f"{path}[{i}]")
    elif kind in ("number", "integer"):
        assert isinstance(value, (int, float)) and not isinstance(value, bool), f"{path}: not a number"
        if kind == "integer":
            assert isinstance(value, int), f"{path}: not an integer"
        assert value >= schema.get("minimum", float("-inf")) and value <= schema.get("maximum", float("inf")), path
    elif kind == "boolean":
        assert isinstance(value, bool), f"{path}: not a boolean"
    elif kind == "string":
        assert isinstance(value, str), f"{path}: not a string"
