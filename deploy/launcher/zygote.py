"""Start the fleet's services by forking one preloaded interpreter (a "zygote").

A fresh ``python -m deploy.launcher.process`` spends ~0.25 s of CPU before it does anything of its own:
the interpreter, numpy, Zenoh, msgpack, our modules (the cloud also scipy). `fleet up` starts
1 + N of them at once on a 2-vCPU machine, so start-up was that CPU divided by two (deploy15:
17 processes, ~5 s of CPU, 2.7 s). The zygote imports all of it once, then forks every service
from itself: each one is still its own OS process (its own PID, process group, Zenoh session and log;
`kill`, `pause` and `restart` faults work on it as before), it only skips the imports.

Fork safety: a process must not fork while other threads run (their locks would be copied
held). The zygote never opens a Zenoh session, and ``OPENBLAS_NUM_THREADS=1`` (set by the launcher)
keeps numpy's BLAS from starting its thread pool; the zygote checks that it is single-threaded
after the preload and refuses to fork otherwise (the launcher then starts fresh interpreters).

Protocol (private pipes to the launcher): the launcher writes one JSON request per line on the
zygote's stdin, ``{"name", "module", "args", "log"}`` (and ``"batch": true`` for
`batch_scheduling`); the zygote answers ``pid <pid>`` (or ``error <why>``) on its stdout, and
``exit <pid> <code>`` when a child ends (``code`` as
`subprocess.Popen.returncode`: negative for a signal). EOF on stdin ends the zygote; its
children die with it (``PR_SET_PDEATHSIG``), as Popen'd services die with the launcher.

A forked child keeps the zygote's command line (``python -m deploy.launcher.zygote --run-dir DIR``), so
``ps`` shows the run folder; its ``comm`` is the service's name (``ps -o comm``, ``top``).
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import json
import logging
import os
import select
import signal
import subprocess
import sys
import threading
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path

# what the services import (deploy.launcher.process imports the rest lazily); scipy is the cloud's (CVT, assignment)
PRELOAD = ("numpy", "msgpack", "zenoh", "deploy.launcher.process", "edge_agent.service", "cloud_service.service",
           "chaos.link", "scipy.optimize", "scipy.spatial")
READY_TIMEOUT_S = 30.0
_PR_SET_PDEATHSIG, _PR_SET_NAME = 1, 15


def die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent dies (even by SIGKILL): a killed launcher
    (or zygote) never leaves a fleet behind. A Popen ``preexec_fn``, and a forked service's first step."""
    with contextlib.suppress(OSError, AttributeError):  # not Linux: the launcher's own cleanup still runs
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def batch_scheduling() -> None:
    """Put the calling thread, and every thread it starts later, under Linux's ``SCHED_BATCH``
    policy: the same CFS share of the CPU as before, but a wake-up of this process no longer
    preempts the one running (it waits for that one's slice or its next sleep). The launcher asks
    for it for the edges of a lockstep fleet (`deploy.launcher.fleet.run_fleet`): many processes that each
    wake once a batch on a 2-vCPU machine; fewer preemptions are fewer cold caches. No-op where
    the policy does not exist. A Popen ``preexec_fn``, and a forked service's first step."""
    policy = getattr(os, "SCHED_BATCH", None)
    if policy is not None:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, os.sched_param(0))


# --------------------------------------------------------------------------- the zygote process


def _threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:  # not Linux: trust Python's count
        return threading.active_count()


def _say(line: str) -> None:
    os.write(1, (line + "\n").encode())  # unbuffered: nothing is left in a buffer a child would copy


def _reap() -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        _say(f"exit {pid} {os.waitstatus_to_exitcode(status)}")


def _serve(preload: Sequence[str]) -> tuple[dict, int, int]:
    """Preload, then fork a child per request. Returns only in a child: (request, wake fds)."""
    for module in preload:
        importlib.import_module(module)
    if _threads() != 1:  # forking a multi-threaded process is unsafe: refuse
        _say(f"error not single-threaded after the preload ({_threads()} threads; is OPENBLAS_NUM_THREADS=1 set?)")
        sys.exit(3)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)  # a child's exit wakes the select below at once
    signal.signal(signal.SIGCHLD, lambda *_: None)
    _say("ready")
    pending = b""
    while True:
        try:
            readable, _, _ = select.select([0, wake_r], [], [])
        except InterruptedError:  # pragma: no cover - PEP 475 retries select itself
            continue
        if wake_r in readable:
            os.read(wake_r, 4096)
        _reap()
        if 0 not in readable:
            continue
        chunk = os.read(0, 65536)
        if not chunk:  # the launcher closed the pipe (or died): end; our children follow (PDEATHSIG)
            os._exit(0)
        pending += chunk
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            try:
                request = json.loads(line)
                if not isinstance(request, dict) or not {"name", "module", "args", "log"} <= request.keys():
                    raise ValueError("a request needs name, module, args and log")
                pid = os.fork()
            except (ValueError, OSError) as exc:
                _say(f"error {type(exc).__name__}: {exc}".replace("\n", " "))
                continue
            if pid == 0:
                return request, wake_r, wake_w
            _say(f"pid {pid}")


def _become(request: dict, zygote: int, wake_r: int, wake_w: int) -> int:
    """In the forked child: detach, take the service's name and log, run its ``main``."""
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    os.close(wake_r)
    os.close(wake_w)
    # its own process group (killpg), in the launcher's session: see deploy.launcher.fleet.ProcessGroup.start
    os.setpgid(0, 0)
    die_with_parent()
    if request.get("batch") is True:
        batch_scheduling()  # before Zenoh starts its threads: they inherit the policy
    if os.getppid() != zygote:  # the zygote died between the fork and the prctl
        return 1
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_NAME, str(request["name"]).encode()[:15])
    fd = os.open(str(request["log"]), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    module = str(request["module"])
    args = [str(a) for a in request["args"]]
    sys.argv = [module, *args]
    code = importlib.import_module(module).main(args)
    return int(code or 0)


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m deploy.launcher.zygote", description=__doc__.split("\n\n")[0])
    parser.add_argument("--run-dir", default="", help="the run folder (shown in ps for the zygote and its children)")
    parser.add_argument("--preload", default=",".join(PRELOAD), help="comma-separated modules to import first")
    args = parser.parse_args(argv)
    zygote = os.getpid()
    request, wake_r, wake_w = _serve([m for m in args.preload.split(",") if m])
    try:
        code = _become(request, zygote, wake_r, wake_w)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:
        traceback.print_exc()
        code = 1
    _exit_fast(code)
    return code  # pragma: no cover - _exit_fast does not return


def _exit_fast(code: int) -> None:
    """End a forked service without the interpreter's teardown of the zygote's whole preload
    (scipy and all: ~0.12 s of CPU a process, measured; 16 of them doubled deploy15's stop). The
    steps of a normal exit that matter are kept: non-daemon threads joined and their atexit hooks
    run (`threading._shutdown`, as at interpreter exit), `atexit` hooks, logging and stdio flushed."""
    import atexit

    threading._shutdown()  # type: ignore[attr-defined]
    atexit._run_exitfuncs()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


# --------------------------------------------------------------------------- the launcher's side


class ZygoteError(RuntimeError):
    """The zygote could not start, or refused a request."""


class ForkedProcess:
    """A service the zygote forked, with the part of `subprocess.Popen` the launcher uses."""

    def __init__(self, zygote: Zygote, pid: int, argv: list[str]):
        self._zygote = zygote
        self.pid = pid
        self.args = argv

    def poll(self) -> int | None:
        return self._zygote.exit_code(self.pid)

    @property
    def returncode(self) -> int | None:
        return self.poll()

    def wait(self, timeout: float | None = None) -> int:
        code = self._zygote.wait_exit(self.pid, timeout)
        if code is None:
            raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
        return code


class Zygote:
    """The launcher's handle on one zygote process (`start` it, `fork` services, `close`)."""

    def __init__(self, popen: subprocess.Popen, log_path: Path):
        self._popen = popen
        self.log_path = log_path
        self._cond = threading.Condition()
        self._replies: list[str] = []  # "pid N" / "error ..." in request order
        self._exits: dict[int, int] = {}
        self._children: set[int] = set()
        self._ready = False
        self._gone = False
        self._request_lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, name="zygote-reader", daemon=True)
        self._reader.start()

    @classmethod
    def start(cls, run_dir: Path, log_path: Path, env: Mapping[str, str],
              preload: Sequence[str] = PRELOAD, preexec_fn=None) -> Zygote:
        """Start the zygote (its preload runs while the caller goes on; `fork` waits for it)."""
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "ab") as err:
            popen = subprocess.Popen([sys.executable, "-m", "deploy.launcher.zygote", "--run-dir", str(run_dir),
                                      "--preload", ",".join(preload)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, env=dict(env),
                                     process_group=0, preexec_fn=preexec_fn)
        return cls(popen, log_path)

    @property
    def pid(self) -> int:
        return self._popen.pid

    def _read(self) -> None:
        assert self._popen.stdout is not None
        for raw in self._popen.stdout:
            word, _, rest = raw.decode(errors="replace").strip().partition(" ")
            with self._cond:
                if word == "ready":
                    self._ready = True
                elif word == "exit":
                    pid, _, code = rest.partition(" ")
                    with contextlib.suppress(ValueError):
                        self._exits[int(pid)] = int(code)
                elif word in ("pid", "error"):
                    self._replies.append(raw.decode(errors="replace").strip())
                self._cond.notify_all()
        self._popen.wait()
        with self._cond:  # the zygote is gone: its children died with it (PDEATHSIG)
            self._gone = True
            for pid in self._children - self._exits.keys():
                self._exits[pid] = -signal.SIGKILL
            self._cond.notify_all()

    def _why_gone(self) -> str:
        with contextlib.suppress(OSError):
            tail = self.log_path.read_text(errors="replace").strip().splitlines()[-3:]
            if tail:
                return " | ".join(tail)
        return f"exit status {self._popen.poll()}"

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: self._ready or self._gone or bool(self._replies), timeout):
                raise ZygoteError(f"the zygote was not ready after {timeout:g} s")
            if self._replies and not self._ready:
                raise ZygoteError(f"the zygote refused to start: {self._replies[0][6:]}")
            if self._gone:
                raise ZygoteError(f"the zygote exited: {self._why_gone()}")

    def fork(self, name: str, module: str, args: Sequence[str], log_path: Path,
             timeout: float = READY_TIMEOUT_S, batch: bool = False) -> ForkedProcess:
        """Fork a service that runs ``module.main(args)`` with stdout and stderr on ``log_path``
        (``batch``: under `batch_scheduling`)."""
        self.wait_ready(timeout)
        request = json.dumps({"name": name, "module": module, "args": list(args), "log": str(log_path),
                              "batch": bool(batch)})
        with self._request_lock:
            with self._cond:
                seen = len(self._replies)
            assert self._popen.stdin is not None
            try:
                self._popen.stdin.write(request.encode() + b"\n")
                self._popen.stdin.flush()
            except (BrokenPipeError, ValueError) as exc:
                raise ZygoteError(f"the zygote is gone: {self._why_gone()}") from exc
            with self._cond:
                if not self._cond.wait_for(lambda: len(self._replies) > seen or self._gone, timeout):
                    raise ZygoteError(f"no answer from the zygote within {timeout:g} s")
                if len(self._replies) <= seen:
                    raise ZygoteError(f"the zygote exited: {self._why_gone()}")
                reply = self._replies[seen]
                if not reply.startswith("pid "):
                    raise ZygoteError(f"the zygote could not fork {name}: {reply[6:]}")
                pid = int(reply[4:])
                self._children.add(pid)
        return ForkedProcess(self, pid, [sys.executable, "-m", module, *args])

    def exit_code(self, pid: int) -> int | None:
        with self._cond:
            return self._exits.get(pid)

    def wait_exit(self, pid: int, timeout: float | None) -> int | None:
        with self._cond:
            self._cond.wait_for(lambda: pid in self._exits, timeout)
            return self._exits.get(pid)

    def close(self, timeout: float = 5.0) -> None:
        """End the zygote (EOF on its stdin); children still running die with it."""
        with contextlib.suppress(OSError, ValueError):
            if self._popen.stdin is not None:
                self._popen.stdin.close()
        try:
            self._popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self._popen.kill()
            self._popen.wait(5)
        self._reader.join(timeout)


if __name__ == "__main__":
    sys.exit(main())
