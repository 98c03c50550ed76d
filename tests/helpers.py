"""Helpers the tests share: a router process, stopping processes, finding orphans, and the
hypothesis strategy of arbitrary msgpack values the decoders are fed."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]


def start_router(*args: str) -> subprocess.Popen:
    """``python -m deploy.launcher.router ARGS`` (e.g. ``--listen tcp/127.0.0.1:PORT`` or ``--config FILE``),
    returned once it printed ``router ready``."""
    proc = subprocess.Popen([sys.executable, "-m", "deploy.launcher.router", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    line = proc.stdout.readline()
    if not line.startswith("router ready"):
        stop_process(proc)
        raise AssertionError(f"the router did not start: {line}{proc.stdout.read()}")
    return proc


@contextmanager
def loopback_router(grace_s: float = 5.0) -> Iterator[str]:
    """A router process listening on a free loopback port; yields its endpoint, stops it after."""
    from common.transport import free_loopback_port

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    proc = start_router("--listen", endpoint)
    try:
        yield endpoint
    finally:
        stop_process(proc, grace_s=grace_s)


def stop_process(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after ``grace_s``; always reaped."""
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def processes_mentioning(text: str, pids: bool = False) -> list:
    """Command lines (``pids``: PIDs) of live processes that mention ``text`` (to find orphans)."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            found.append(int(pid) if pids else cmd)
    return found


# any msgpack value (nested lists and maps of scalars): what a hostile peer can put on a key
msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=10)
    | st.binary(max_size=64),
    lambda children: st.lists(children, max_size=5)
    | st.dictionaries(st.text(max_size=8) | st.integers(-(2**63), 2**64 - 1), children, max_size=5),
    max_leaves=20,
)
