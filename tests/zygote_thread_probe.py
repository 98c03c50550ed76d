"""Imported by a zygote in the tests: starts a thread at import, so the zygote must refuse to fork."""

import threading

_STOP = threading.Event()
threading.Thread(target=_STOP.wait, daemon=True).start()
