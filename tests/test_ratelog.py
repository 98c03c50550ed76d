"""Bounded-rate logging of rejections (`common.ratelog`), on a counter clock."""

from __future__ import annotations

import logging

from common.protocol import DecodeStats, decode_reference
from common.ratelog import RateLimitedLog


class Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def logger() -> tuple[logging.Logger, Lines]:
    lg = logging.getLogger("test.ratelog")
    lg.propagate = False
    lg.handlers = [h := Lines()]
    lg.setLevel(logging.DEBUG)
    return lg, h


def test_first_lines_in_full_then_one_summary_per_interval():
    lg, out = logger()
    now = [0.0]
    rl = RateLimitedLog(lg, "uav 3: rejected", first=3, interval_s=10.0, clock=lambda: now[0])
    for i in range(1000):  # a flood: 100 a second for 10 s
        now[0] = i * 0.01
        rl.add("mac" if i % 2 else "payload", f"bad {i}")
    assert out.lines[:3] == ["uav 3: rejected: bad 0", "uav 3: rejected: bad 1",
                             "uav 3: rejected: bad 2 (from now on counted, and summed up every 10 s)"]
    assert len(out.lines) == 3  # 9.99 s after the third: no summary yet
    now[0] = 12.0
    rl.add("mac", "bad 1000")
    assert len(out.lines) == 4 and "998 more" in out.lines[3] and "mac 500" in out.lines[3] \
        and "payload 498" in out.lines[3] and "1001 in all" in out.lines[3]
    rl.add("mac", "bad 1001")  # within the next interval: counted, not written
    assert len(out.lines) == 4
    rl.flush()
    assert len(out.lines) == 5 and "1 more" in out.lines[4] and "1002 in all" in out.lines[4]
    rl.flush()  # nothing left to sum up
    assert len(out.lines) == 5 and rl.total == 1002


def test_a_message_function_runs_only_for_lines_written():
    lg, out = logger()
    calls = []
    rl = RateLimitedLog(lg, "x", first=1, interval_s=1e9, clock=lambda: 0.0)
    for _ in range(50):
        rl.add("r", lambda: calls.append(1) or "text")
    assert len(calls) == 1 and len(out.lines) == 1


def test_decode_stats_count_every_rejection_and_log_at_a_bounded_rate():
    lg, out = logger()
    stats = DecodeStats(RateLimitedLog(lg, "uav 1: rejected", first=2, interval_s=1e9, clock=lambda: 0.0))
    for _ in range(100):
        assert stats.decode(decode_reference, b"\x00garbage") is None
    assert stats.rejected_total == 100 and len(out.lines) == 2
    assert out.lines[0].startswith("uav 1: rejected: reference: ")
