"""A service stand-in for the zygote tests: ``main(argv)`` does what argv says.

    exit N        print a line (pid, process group, args) and return N
    sleep S       sleep S seconds, then return 0
    env NAME...   print NAME=value for each
    raise         raise RuntimeError
"""

from __future__ import annotations

import os
import sys
import time


def main(argv: list[str]) -> int:
    what = argv[0]
    print(f"probe pid={os.getpid()} pgid={os.getpgid(0)} argv={sys.argv}", flush=True)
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
    return 2
