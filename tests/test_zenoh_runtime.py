"""The launcher's Zenoh runtime layout: every process it starts gets one worker thread per Zenoh
async runtime (`deploy.launcher.fleet.ZENOH_RUNTIME`), unless the user set ``ZENOH_RUNTIME`` already; and
Zenoh accepts the layout (it panics on one it cannot parse)."""

from __future__ import annotations

import os
import subprocess
import sys

from deploy.launcher.fleet import ZENOH_RUNTIME, ProcessGroup

PRINT_ENV = "import os; print(os.environ.get('ZENOH_RUNTIME'))"


def _child_sees(tmp_path) -> str:
    procs = ProcessGroup(tmp_path / "logs")
    proc = procs.start("probe", [sys.executable, "-c", PRINT_ENV])
    try:
        assert proc.popen.wait(timeout=30) == 0
        return proc.log_path.read_text().strip()
    finally:
        procs.stop_all()


def test_started_processes_get_one_worker_per_zenoh_runtime(tmp_path, monkeypatch):
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    assert _child_sees(tmp_path) == ZENOH_RUNTIME
    assert "rx: (worker_threads: 1)" in ZENOH_RUNTIME and "app: (worker_threads: 1)" in ZENOH_RUNTIME


def test_the_users_zenoh_runtime_wins(tmp_path, monkeypatch):
    monkeypatch.setenv("ZENOH_RUNTIME", "(rx: (worker_threads: 3))")
    assert _child_sees(tmp_path) == "(rx: (worker_threads: 3))"


def test_zenoh_accepts_the_layout():
    code = ("from common.transport import open_router; s = open_router(['tcp/127.0.0.1:0']); s.close(); "
            "print('opened')")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for layout, ok in ((ZENOH_RUNTIME, True), ("(rx: (worker_thread: 1))", False)):  # a typo: Zenoh panics
        run = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=60,
                             env=dict(os.environ, ZENOH_RUNTIME=layout))
        assert (run.returncode == 0 and "opened" in run.stdout) == ok, run.stderr[-500:]
