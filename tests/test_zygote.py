"""`deploy.launcher.zygote`: services forked from one preloaded interpreter are real, separate processes
(their own pid, session, name and log), their exit statuses reach the launcher as Popen's would,
they die with the zygote, and a zygote that cannot serve is reported (the launcher then starts
fresh interpreters). Real processes, no network."""

from __future__ import annotations

import logging
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from deploy.launcher.fleet import ZENOH_RUNTIME, ProcessGroup, child_env, python_argv
from deploy.launcher.zygote import Zygote, ZygoteError

PROBE = "tests.zygote_probe"


@pytest.fixture
def zygote(tmp_path):
    z = Zygote.start(tmp_path, tmp_path / "zygote.log", child_env(), preload=(PROBE,))
    yield z
    z.close()


def _gone(pid: int, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not Path(f"/proc/{pid}").exists():
            return True
        time.sleep(0.05)
    return False


def test_a_forked_service_is_its_own_process_with_its_log_and_exit_status(zygote, tmp_path):
    log = tmp_path / "probe.log"
    child = zygote.fork("probe-one", PROBE, ["exit", "3"], log)
    assert child.wait(timeout=10) == 3 and child.poll() == 3 and child.returncode == 3
    text = log.read_text()
    # its own process group (the launcher's killpg), in the launcher's session (one scheduler autogroup)
    assert f"pid={child.pid} pgid={child.pid} sid={os.getsid(0)}" in text
    assert child.pid not in (os.getpid(), zygote.pid)
    assert "argv=['tests.zygote_probe', 'exit', '3']" in text


def test_a_running_child_has_the_services_name_and_no_status_yet(zygote, tmp_path):
    log = tmp_path / "edge7.log"
    child = zygote.fork("edge7", PROBE, ["sleep", "30"], log)
    try:
        deadline = time.monotonic() + 10
        while "probe pid" not in (log.read_text() if log.exists() else "") and time.monotonic() < deadline:
            time.sleep(0.02)  # the child names itself before it runs the service
        assert Path(f"/proc/{child.pid}/comm").read_text().strip() == "edge7"
        assert child.poll() is None
        with pytest.raises(Exception, match="timed out"):
            child.wait(timeout=0.2)
    finally:
        os.killpg(child.pid, signal.SIGKILL)
    assert child.wait(timeout=10) == -signal.SIGKILL  # a signal: negative, as Popen.returncode


def test_a_service_that_raises_exits_1_with_its_traceback_in_its_log(zygote, tmp_path):
    log = tmp_path / "bad.log"
    assert zygote.fork("bad", PROBE, ["raise"], log).wait(timeout=10) == 1
    assert "RuntimeError: the probe was told to fail" in log.read_text()


def test_a_service_exits_like_an_interpreter_threads_joined_hooks_run_output_flushed(zygote, tmp_path):
    log = tmp_path / "late.log"
    assert zygote.fork("late", PROBE, ["late"], log).wait(timeout=10) == 4
    text = log.read_text()
    assert "thread finished" in text and "atexit hook ran" in text and "buffered line, no flush" in text
    assert text.index("thread finished") < text.index("atexit hook ran")  # threads first, as at exit
    assert zygote.fork("sysexit", PROBE, ["sysexit", "5"], tmp_path / "s.log").wait(timeout=10) == 5


def test_children_see_the_launchers_environment(zygote, tmp_path, monkeypatch):
    log = tmp_path / "env.log"
    assert zygote.fork("env", PROBE, ["env", "ZENOH_RUNTIME", "OPENBLAS_NUM_THREADS"], log).wait(timeout=10) == 0
    text = log.read_text()
    expected = os.environ.get("ZENOH_RUNTIME", ZENOH_RUNTIME)
    assert f"ZENOH_RUNTIME={expected}" in text
    assert f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', '1')}" in text


def test_children_die_with_the_zygote_and_are_reported_killed(zygote, tmp_path):
    child = zygote.fork("orphan-to-be", PROBE, ["sleep", "60"], tmp_path / "o.log")
    os.kill(zygote.pid, signal.SIGKILL)
    assert _gone(child.pid), "a child outlived its zygote"
    assert child.wait(timeout=10) == -signal.SIGKILL
    with pytest.raises(ZygoteError, match="gone|exited"):
        zygote.fork("late", PROBE, ["exit", "0"], tmp_path / "late.log", timeout=5)


def test_close_ends_the_zygote_and_any_child_left(zygote, tmp_path):
    child = zygote.fork("left", PROBE, ["sleep", "60"], tmp_path / "left.log")
    zygote.close()
    assert _gone(zygote.pid) and _gone(child.pid)


def test_a_garbage_request_is_answered_and_the_zygote_serves_on(zygote, tmp_path):
    zygote.wait_ready()
    stdin = zygote._popen.stdin
    for garbage in (b"not json\n", b"[1, 2]\n", b'{"name": "x"}\n'):
        stdin.write(garbage)
        stdin.flush()
    deadline = time.monotonic() + 10
    while len(zygote._replies) < 3 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert [r.split()[0] for r in zygote._replies] == ["error"] * 3
    assert zygote.fork("after", PROBE, ["exit", "0"], tmp_path / "after.log").wait(timeout=10) == 0


@pytest.mark.parametrize(("preload", "why"), [
    ("no_such_module_for_the_zygote", "no_such_module_for_the_zygote"),  # its import fails: the log's tail
    ("tests.zygote_thread_probe", "not single-threaded"),  # it starts a thread: forking would be unsafe
])
def test_a_zygote_that_cannot_serve_says_why(tmp_path, preload, why):
    z = Zygote.start(tmp_path, tmp_path / "zygote.log", child_env(), preload=(preload,))
    try:
        with pytest.raises(ZygoteError, match=why):
            z.fork("x", PROBE, ["exit", "0"], tmp_path / "x.log")
    finally:
        z.close()


def test_the_launcher_falls_back_to_fresh_interpreters(tmp_path, caplog):
    procs = ProcessGroup(tmp_path / "logs")
    procs.zygote = Zygote.start(tmp_path, tmp_path / "zygote.log", child_env(), preload=("no_such_module_x",))
    with caplog.at_level(logging.WARNING, logger="neurotwin.fleet"):
        proc = procs.start("svc", python_argv("deploy.launcher.process", "--help"))
    try:
        assert procs.zygote is None  # closed: later processes start fresh too
        assert proc.popen.wait(timeout=30) == 0
        assert "usage: python -m deploy.launcher.process" in proc.log_path.read_text()
        assert any("starting fresh interpreters" in r.message for r in caplog.records)
        assert "no_such_module_x" in (tmp_path / "zygote.log").read_text()  # its log is kept: not empty
    finally:
        procs.stop_all()


def test_only_services_are_forked(tmp_path):
    procs = ProcessGroup(tmp_path / "logs")
    procs.start_zygote(tmp_path)
    try:
        other = procs.start("other", [sys.executable, "-c",
                                      "import os; print(os.getppid(), os.getpgid(0) == os.getpid(), os.getsid(0))"])
        assert other.popen.wait(timeout=30) == 0
        # Popen'd by the launcher itself, in its own process group and the launcher's session
        assert other.log_path.read_text().split() == [str(os.getpid()), "True", str(os.getsid(0))]
        svc = procs.start("svc", python_argv("deploy.launcher.process", "--help"))
        assert svc.popen.wait(timeout=30) == 0
        assert Path(f"/proc/{svc.popen.pid}").exists() is False
        assert type(svc.popen).__name__ == "ForkedProcess"
    finally:
        procs.stop_all()
    assert procs.zygote is None
    assert not (tmp_path / "logs" / "zygote.log").exists()  # it had nothing to say
