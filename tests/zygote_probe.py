"""A service stand-in for the zygote tests: ``main(argv)`` does what argv says.

    exit N        print a line (pid, process group, args) and return N
    sleep S       sleep S seconds, then return 0
    env NAME...   print NAME=value for each
    raise         raise RuntimeError
    late          register an atexit hook and start a thread that prints after main returned
"""

from __future__ import annotations

import atexit
import os
import sys
import threading
import time


def main(argv: list[str]) -> int:
    what = argv[0]
    print(f"probe pid={os.getpid()} pgid={os.getpgid(0)} sid={os.getsid(0)} argv={sys.argv}", flush=True)
    if what == "exit":
        return int(argv[1])
    if what == "sleep":
        time.sleep(float(argv[1]))
        return 0
    if what == "env":
        for name in argv[1:]:
            print(f"{name}={os.environ.get(name)}", flush=True)
        return 0
    if what == "raise":
        raise RuntimeError("the probe was told to fail")
    if what == "late":
        atexit.register(lambda: print("atexit hook ran", flush=True))
        threading.Thread(target=lambda: (time.sleep(0.3), print("thread finished", flush=True))).start()
        print("buffered line, no flush")  # the exit must flush it
        return 4
    if what == "sysexit":
        sys.exit(int(argv[1]))
    return 2
