"""The transport every service is handed: a thin interface over one Zenoh 1.10 session.

`Transport` is what the cloud service, edge agents, clock and recorder see; ``chaos`` wraps it
and ``deploy`` decides which one a service gets. Payloads are plain bytes (see
`common.protocol`); keys are full key expressions (``neurotwin/<fleet>/...``).

Implementations:

- `ZenohTransport`: one Zenoh session in client mode (``zenoh_client_config``), connected to a
  router (``open_router`` / ``python -m deploy.launcher.router``). Publishers are cached per key.
- `LocalTransport`: handles on an in-memory `LocalBus`, delivering synchronously in the caller's
  thread. For unit tests of services without a network only; integration tests use Zenoh.

Callback rules (both implementations): handlers run on the transport's delivery thread
(Zenoh's, for `ZenohTransport`) and must be quick: decode, then push to a queue (`Inbox`).
An exception in a handler is logged and swallowed, never raised into Zenoh.

Zenoh hazards handled here (DESIGN.md): every declared entity is undeclared and the session
closed by `close()` (a process with a live callback subscriber never exits; as a safety net,
open transports are also closed at interpreter shutdown); a forked child that opens a session
hangs, so start service processes with ``subprocess`` or multiprocessing ``spawn``.
"""

from __future__ import annotations

import atexit
import json
import logging
import queue
import re
import socket
import threading
import weakref
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from common.endpoints import ConnectError as ConnectError  # re-exported: what a failed open raises
from common.endpoints import check_endpoints, config_endpoints, connect_failure, load_config, zenoh_error_text
from common.protocol import key_intersects

log = logging.getLogger(__name__)

Handler = Callable[[str, bytes], None]
LivelinessHandler = Callable[[str, bool], None]
QueryHandler = Callable[[str], "bytes | None"]

# Zenoh 1.10 turns shared memory on by default ("lazy": a 16 MiB pool per process, used for
# payloads >= 3 KB -- here the flight-log chunks and the cloud's record). Filling the fresh pool
# costs a page fault and a page clear per 4 KiB in every process: measured on deploy15, an edge
# took ~2,500 page faults in 1.5 s of stepping with it and ~250 without (its kernel time 29 % -> 13 %),
# and the fleet's stepping fell by about a quarter (README, performance). Our payloads
# are small and our hosts are separate machines in a real deployment, so it is off unless a
# Zenoh config file given to us sets it.
SHARED_MEMORY = False


class TransportClosed(RuntimeError):
    """An operation on a transport after `close()`."""


@runtime_checkable
class Subscription(Protocol):
    """A declared subscriber / liveliness watcher / queryable; ``undeclare()`` is idempotent."""

    def undeclare(self) -> None: ...


@runtime_checkable
class Token(Protocol):
    """A declared liveliness token; ``undeclare()`` (idempotent) makes watchers see it gone."""

    def undeclare(self) -> None: ...


@runtime_checkable
class Transport(Protocol):
    """What a service needs from the network."""

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on the concrete key ``key``."""

    def subscribe(self, key_expr: str, handler: Handler) -> Subscription:
        """Call ``handler(key, payload)`` for every put matching ``key_expr`` (keep it tiny)."""

    def declare_token(self, key: str) -> Token:
        """Declare a liveliness token on ``key`` (gone when undeclared, closed or the process dies)."""

    def watch_liveliness(self, key_expr: str, on_change: LivelinessHandler) -> Subscription:
        """Call ``on_change(key, alive)`` on token changes; existing tokens are reported first."""

    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription:
        """Answer ``get`` on ``key`` with ``handler(queried_key)`` (None: no answer)."""

    def get(self, key: str, timeout_s: float) -> bytes | None:
        """The first answer to a query on ``key``, or None if none arrives within ``timeout_s``."""

    def close(self) -> None:
        """Undeclare everything and release the connection. Idempotent."""


def _safe(what: str, fn: Callable[..., Any], *args: Any) -> Any:
    try:
        return fn(*args)
    except Exception:
        log.exception("transport: %s raised; swallowed", what)
        return None


class Inbox:
    """A thread-safe queue usable as a subscription handler: ``transport.subscribe(k, inbox)``.

    Zenoh callbacks then only enqueue; the service drains with ``get`` / ``drain``. A bounded
    inbox (``maxsize``) drops the newest item when full and counts it in ``dropped``.
    """

    def __init__(self, maxsize: int = 0) -> None:
        self._q: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize)
        self.dropped = 0

    def __call__(self, key: str, payload: bytes) -> None:
        try:
            self._q.put_nowait((key, payload))
        except queue.Full:
            self.dropped += 1

    def get(self, timeout_s: float | None = None) -> tuple[str, bytes] | None:
        """The next (key, payload), waiting up to ``timeout_s`` (None: forever); None on timeout."""
        try:
            return self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self) -> list[tuple[str, bytes]]:
        """Everything queued now, without waiting."""
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out

    def __len__(self) -> int:
        return self._q.qsize()


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (racy, fine for tests and local fleets)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- Zenoh configs


def _insert(config: Any, key: str, value: Any) -> None:
    config.insert_json5(key, json.dumps(value))


def _security(config: Any, *, user: str | None, password: str | None, credentials_file: str | None,
              tls_root_ca: str | None, tls_cert: str | None, tls_key: str | None, mtls: bool | None,
              side: str, access_control: Mapping[str, Any] | None = None) -> None:
    """Insert user/password auth, TLS file paths (``side`` "listen" or "connect") and ACL into ``config``.

    Zenoh 1.10 key names (DESIGN.md): ``transport/auth/usrpwd/{user,password,dictionary_file}``,
    ``transport/link/tls/{root_ca_certificate, <side>_certificate, <side>_private_key, enable_mtls}``.
    """
    if (user is None) != (password is None):
        raise ValueError("user and password go together")
    if user is not None:
        _insert(config, "transport/auth/usrpwd/user", user)
        _insert(config, "transport/auth/usrpwd/password", password)
    if credentials_file is not None:
        _insert(config, "transport/auth/usrpwd/dictionary_file", str(credentials_file))
    if (tls_cert is None) != (tls_key is None):
        raise ValueError("tls_cert and tls_key go together")
    if tls_root_ca is not None:
        _insert(config, "transport/link/tls/root_ca_certificate", str(tls_root_ca))
    if tls_cert is not None:
        _insert(config, f"transport/link/tls/{side}_certificate", str(tls_cert))
        _insert(config, f"transport/link/tls/{side}_private_key", str(tls_key))
    if mtls is not None:
        _insert(config, "transport/link/tls/enable_mtls", bool(mtls))
    if access_control is not None:
        _insert(config, "access_control", dict(access_control))


def _base_config(config_file: str | None, section: str = "connect") -> Any:
    """A `zenoh.Config` from ``config_file`` (json5, checked by `common.endpoints.load_config`: its
    ``section`` endpoints, the files it names) or Zenoh's defaults, with shared memory off unless the
    file says otherwise (`SHARED_MEMORY`)."""
    import zenoh

    if not config_file:
        config = zenoh.Config()
    else:
        config = load_config(config_file, section=section)
        if "shared_memory" in Path(config_file).read_text(encoding="utf-8"):
            return config  # the file decides
    _insert(config, "transport/shared_memory/enabled", SHARED_MEMORY)
    return config


def zenoh_client_config(
    connect: Iterable[str],
    *,
    connect_timeout_ms: int = -1,
    lease_ms: int | None = None,
    retry_init_ms: int = 100,
    retry_max_ms: int = 500,
    extra: Mapping[str, Any] | None = None,
    config_file: str | None = None,
    user: str | None = None,
    password: str | None = None,
    tls_root_ca: str | None = None,
    tls_cert: str | None = None,
    tls_key: str | None = None,
) -> Any:
    """A client-mode `zenoh.Config` connecting to the routers ``connect`` (e.g. ``tcp/127.0.0.1:7447``).

    Security (issue 6, see deploy/README.md): ``config_file`` is a client json5 to start from
    (deploy/zenoh/*.json5, or one `neurotwin certs` wrote); ``connect`` then replaces its endpoints
    only if not empty. ``user``/``password`` authenticate to a router with usrpwd auth;
    ``tls_root_ca`` verifies a ``tls/...`` router, ``tls_cert``/``tls_key`` are this client's
    certificate for mutual TLS.

    ``connect_timeout_ms=-1`` makes ``open`` wait for a router instead of failing; reconnect
    retries start at ``retry_init_ms`` and back off to ``retry_max_ms``; ``lease_ms`` bounds how
    long a frozen process keeps its liveliness tokens (Zenoh default 10 s). Multicast scouting
    is off, so nothing but the given endpoints is touched. ``extra`` maps config paths to values.
    """
    endpoints = check_endpoints(connect)
    if not endpoints and not config_file:
        raise ValueError("zenoh_client_config: need at least one router endpoint to connect to")
    config = _base_config(config_file)
    _insert(config, "mode", "client")
    if endpoints:
        _insert(config, "connect/endpoints", endpoints)
    elif not json.loads(config.get_json("connect/endpoints") or "[]"):
        raise ValueError(f"zenoh_client_config: {config_file} names no connect/endpoints and none were given")
    _insert(config, "connect/timeout_ms", int(connect_timeout_ms))
    _insert(
        config,
        "connect/retry",
        {"period_init_ms": retry_init_ms, "period_max_ms": retry_max_ms, "period_increase_factor": 2},
    )
    _insert(config, "scouting/multicast/enabled", False)
    _insert(config, "scouting/gossip/enabled", False)
    if lease_ms is not None:
        _insert(config, "transport/link/tx/lease", int(lease_ms))
    _security(config, user=user, password=password, credentials_file=None, tls_root_ca=tls_root_ca,
              tls_cert=tls_cert, tls_key=tls_key, mtls=None, side="connect")
    for k, v in (extra or {}).items():
        _insert(config, k, v)
    return config


def zenoh_peer_config(connect: Iterable[str], listen: Iterable[str] = ("tcp/127.0.0.1:0",), *,
                      lease_ms: int | None = None) -> Any:
    """A peer-mode `zenoh.Config` for a service on the router's host: it connects to the routers
    ``connect`` (discovery, and everyone who is not a peer), listens on ``listen`` (loopback, a free
    port) and opens direct links to the other peers it learns of from the router's gossip, so the
    control link between peers skips the router. Otherwise as `zenoh_client_config` (reconnects,
    lease, no multicast). A direct link is not seen by the router's access control, nor cut by a
    router fault."""
    config = zenoh_client_config(connect, lease_ms=lease_ms)
    _insert(config, "mode", "peer")
    _insert(config, "listen/endpoints", list(listen))
    _insert(config, "scouting/gossip/enabled", True)
    return config


def zenoh_router_config(
    listen: Iterable[str],
    *,
    connect: Iterable[str] = (),
    lease_ms: int | None = None,
    extra: Mapping[str, Any] | None = None,
    config_file: str | None = None,
    credentials_file: str | None = None,
    tls_root_ca: str | None = None,
    tls_cert: str | None = None,
    tls_key: str | None = None,
    mtls: bool | None = None,
    access_control: Mapping[str, Any] | None = None,
) -> Any:
    """A router-mode `zenoh.Config` listening only on ``listen``, optionally peering with routers
    ``connect`` (multi-host). Multicast scouting is off.

    Security (issue 6, see deploy/README.md): ``config_file`` is a router json5 to start from
    (deploy/zenoh/router.json5: access control, usrpwd, mutual TLS); ``listen`` then replaces its
    endpoints only if not empty. ``credentials_file`` is the usrpwd dictionary (``user:password``
    lines); ``tls_cert``/``tls_key`` the router's certificate for ``tls/...`` endpoints;
    ``mtls=True`` demands a client certificate signed by ``tls_root_ca``; ``access_control`` is
    Zenoh's ACL section (`deploy.tools.certs.access_control`).
    """
    listen = check_endpoints(listen, listen=True)
    if not listen and not config_file:
        raise ValueError("zenoh_router_config: need at least one listen endpoint")
    config = _base_config(config_file, section="listen")
    _insert(config, "mode", "router")
    if listen:
        _insert(config, "listen/endpoints", listen)
    connect = check_endpoints(connect)
    if connect:
        _insert(config, "connect/endpoints", connect)
        _insert(config, "connect/retry", {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2})
    _insert(config, "scouting/multicast/enabled", False)
    if lease_ms is not None:
        _insert(config, "transport/link/tx/lease", int(lease_ms))
    _security(config, user=None, password=None, credentials_file=credentials_file, tls_root_ca=tls_root_ca,
              tls_cert=tls_cert, tls_key=tls_key, mtls=mtls, side="listen", access_control=access_control)
    for k, v in (extra or {}).items():
        _insert(config, k, v)
    return config


def open_router(listen: Iterable[str], **kwargs: Any) -> Any:
    """Open an embedded Zenoh router session (see `zenoh_router_config`), listening once it returns;
    the caller closes it. `ConnectError` (one line) when it cannot listen (a port taken, an address
    not on this host)."""
    import zenoh

    config = zenoh_router_config(listen, **kwargs)
    try:
        return zenoh.open(config)
    except Exception as exc:  # zenoh.ZError
        where = ", ".join(config_endpoints(config, "listen")) or "its endpoints"
        text = zenoh_error_text(exc)
        os_error = re.search(r"([^:\[\]]+\(os error \d+\))", text)  # "Address already in use (os error 98)"
        raise ConnectError(f"the router cannot listen on {where}: "
                           f"{os_error.group(1).strip() if os_error else text}") from None


# --------------------------------------------------------------------------- ZenohTransport

_OPEN: weakref.WeakSet[ZenohTransport] = weakref.WeakSet()
_SHUTDOWN_HOOKED = False
_HOOK_LOCK = threading.Lock()


def _close_all_open() -> None:
    for t in list(_OPEN):
        _safe("close at shutdown", t.close)


def _hook_shutdown() -> None:
    """Close open transports at interpreter shutdown.

    A plain ``atexit`` hook runs too late: the interpreter already hangs waiting on Zenoh before
    atexit handlers run. ``threading._register_atexit`` runs first (measured with 1.10.2).
    """
    global _SHUTDOWN_HOOKED
    with _HOOK_LOCK:
        if _SHUTDOWN_HOOKED:
            return
        _SHUTDOWN_HOOKED = True
        register = getattr(threading, "_register_atexit", None)
        try:
            if register is not None:
                register(_close_all_open)
            else:  # pragma: no cover
                atexit.register(_close_all_open)
        except RuntimeError:  # already shutting down
            pass


class _ZHandle:
    """Owner of one declared Zenoh entity (subscriber, queryable, liveliness token/subscriber)."""

    def __init__(self, owner: ZenohTransport, entity: Any, what: str) -> None:
        self._owner = owner
        self._entity: Any = entity
        self.what = what

    def undeclare(self) -> None:
        entity, self._entity = self._entity, None
        if entity is None:
            return
        self._owner._forget(self)
        _safe(f"undeclare {self.what}", entity.undeclare)

    def __enter__(self) -> _ZHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()

    def __repr__(self) -> str:
        return f"<{self.what}{' (undeclared)' if self._entity is None else ''}>"


def _open_failure(config: Any, exc: BaseException) -> ConnectError:
    try:
        timeout_ms = json.loads(config.get_json("connect/timeout_ms") or "-1")
    except Exception:
        timeout_ms = -1
    timeout_s = timeout_ms / 1000 if isinstance(timeout_ms, int | float) and timeout_ms >= 0 else None
    return connect_failure(exc, config_endpoints(config), timeout_s)


class ZenohTransport:
    """`Transport` over one Zenoh session (``ZenohTransport(zenoh_client_config([...]))``).

    ``congestion_control="block"`` (default) makes a put wait rather than drop when the link is
    congested: lockstep runs must not lose messages silently; chaos decides about losses.
    """

    def __init__(self, config: Any, *, congestion_control: str = "block", express: bool = False) -> None:
        import zenoh

        self._z = zenoh
        if congestion_control not in ("block", "drop"):
            raise ValueError("congestion_control must be 'block' or 'drop'")
        self._cc = zenoh.CongestionControl.BLOCK if congestion_control == "block" else zenoh.CongestionControl.DROP
        self._express = express
        self._lock = threading.Lock()
        self._publishers: dict[str, Any] = {}
        self._handles: set[_ZHandle] = set()
        self._closed = False
        try:
            self._session = zenoh.open(config)
        except Exception as exc:  # zenoh.ZError: nothing answered in time, credentials refused
            raise _open_failure(config, exc) from None
        _OPEN.add(self)
        _hook_shutdown()

    @classmethod
    def connect(cls, endpoints: Iterable[str], **config_kwargs: Any) -> ZenohTransport:
        """Shortcut: a client transport connected to ``endpoints`` (see `zenoh_client_config`)."""
        return cls(zenoh_client_config(endpoints, **config_kwargs))

    @property
    def session(self) -> Any:
        """The underlying `zenoh.Session` (for tools; services use the methods)."""
        return self._session

    @property
    def closed(self) -> bool:
        return self._closed

    def _check(self) -> None:
        if self._closed:
            raise TransportClosed("transport is closed")

    def _register(self, entity: Any, what: str) -> _ZHandle:
        h = _ZHandle(self, entity, what)
        with self._lock:
            if self._closed:
                _safe(f"undeclare {what}", entity.undeclare)
                raise TransportClosed("transport is closed")
            self._handles.add(h)
        return h

    def _forget(self, h: _ZHandle) -> None:
        with self._lock:
            self._handles.discard(h)

    def put(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            with self._lock:
                self._check()
                pub = self._publishers.get(key)
                if pub is None:
                    pub = self._session.declare_publisher(key, congestion_control=self._cc, express=self._express)
                    self._publishers[key] = pub
        if self._closed:
            raise TransportClosed("transport is closed")
        pub.put(payload)

    def subscribe(self, key_expr: str, handler: Handler) -> Subscription:
        self._check()
        put = self._z.SampleKind.PUT

        def on_sample(sample: Any) -> None:
            if self._closed or sample.kind != put:
                return
            try:
                handler(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:
                log.exception("transport: subscriber handler for %s raised; swallowed", key_expr)

        sub = self._session.declare_subscriber(key_expr, on_sample)
        return self._register(sub, f"subscriber {key_expr}")

    def declare_token(self, key: str) -> Token:
        self._check()
        token = self._session.liveliness().declare_token(key)
        return self._register(token, f"token {key}")

    def watch_liveliness(self, key_expr: str, on_change: LivelinessHandler) -> Subscription:
        self._check()
        put = self._z.SampleKind.PUT

        def on_sample(sample: Any) -> None:
            if self._closed:
                return
            try:
                on_change(str(sample.key_expr), sample.kind == put)
            except Exception:
                log.exception("transport: liveliness handler for %s raised; swallowed", key_expr)

        sub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return self._register(sub, f"liveliness watcher {key_expr}")

    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription:
        self._check()
        concrete = "*" not in key

        def on_query(query: Any) -> None:
            try:
                if self._closed:
                    return
                asked = str(query.key_expr)
                try:
                    payload = handler(asked)
                except Exception:
                    log.exception("transport: queryable handler for %s raised; swallowed", key)
                    query.reply_err(b"queryable handler failed")
                    return
                if payload is not None:
                    query.reply(key if concrete else asked, payload)
            except Exception:
                log.exception("transport: replying to a query on %s failed", key)
            finally:
                _safe("query.drop", query.drop)

        q = self._session.declare_queryable(key, on_query)
        return self._register(q, f"queryable {key}")

    def liveliness_get(self, key_expr: str, timeout_s: float) -> list[str]:
        """The keys of the liveliness tokens matching ``key_expr`` now, one entry per reply (Zenoh
        1.10: a token of this session is answered once locally and once more by a router that
        accepted it). Not part of `Transport`: for the plain transports' start-up checks."""
        self._check()
        replies = self._session.liveliness().get(key_expr, timeout=float(timeout_s))
        return [str(r.ok.key_expr) for r in replies if r.ok is not None]

    def get(self, key: str, timeout_s: float) -> bytes | None:
        self._check()
        replies = self._session.get(key, timeout=float(timeout_s))
        for reply in replies:
            ok = reply.ok
            if ok is not None:
                return ok.payload.to_bytes()
        return None

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = list(self._handles), set()
            publishers, self._publishers = list(self._publishers.values()), {}
        for h in handles:
            entity, h._entity = h._entity, None
            if entity is not None:
                _safe(f"undeclare {h.what}", entity.undeclare)
        for p in publishers:
            _safe("undeclare publisher", p.undeclare)
        _safe("session.close", self._session.close)
        _OPEN.discard(self)

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- LocalTransport


class _LocalEntry:
    def __init__(self, owner: LocalTransport, kind: str, key: str, fn: Callable[..., Any] | None) -> None:
        self.owner = owner
        self.kind = kind  # "sub" | "live" | "query" | "token"
        self.key = key
        self.fn = fn
        self.active = True

    def undeclare(self) -> None:
        self.owner._bus._remove(self)

    def __enter__(self) -> _LocalEntry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()


class LocalBus:
    """An in-process message bus shared by several `LocalTransport` handles (unit tests only).

    Delivery is synchronous, in the publisher's thread, in declaration order. ``puts`` counts
    (key, payload bytes) published, for assertions.
    """

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._entries: list[_LocalEntry] = []
        self.puts: list[tuple[str, int]] = []

    def transport(self) -> LocalTransport:
        """A new handle on this bus."""
        return LocalTransport(self)

    def _add(self, e: _LocalEntry) -> None:
        with self._lock:
            self._entries.append(e)
            existing = [x.key for x in self._entries if x.kind == "token" and x.active]
            watchers = [x for x in self._entries if x.kind == "live" and x.active]
        if e.kind == "token":
            for w in watchers:
                if key_intersects(w.key, e.key):
                    _safe("liveliness handler", w.fn, e.key, True)
        elif e.kind == "live":
            for k in existing:
                if key_intersects(e.key, k):
                    _safe("liveliness handler", e.fn, k, True)

    def _remove(self, e: _LocalEntry) -> None:
        with self._lock:
            if not e.active:
                return
            e.active = False
            self._entries.remove(e)
            watchers = [x for x in self._entries if x.kind == "live" and x.active]
        if e.kind == "token":
            for w in watchers:
                if key_intersects(w.key, e.key):
                    _safe("liveliness handler", w.fn, e.key, False)

    def _matching(self, kind: str, key: str) -> list[_LocalEntry]:
        with self._lock:
            return [x for x in self._entries if x.kind == kind and x.active and key_intersects(x.key, key)]

    def _put(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.puts.append((key, len(payload)))
        for s in self._matching("sub", key):
            if s.active:
                _safe(f"subscriber handler {s.key}", s.fn, key, payload)

    def _get(self, key: str) -> bytes | None:
        for q in self._matching("query", key):
            asked = key
            out = _safe(f"queryable handler {q.key}", q.fn, asked)
            if out is not None:
                return bytes(out)
        return None


class LocalTransport:
    """`Transport` on a `LocalBus` (synchronous, in-memory). NOT for integration tests."""

    def __init__(self, bus: LocalBus | None = None) -> None:
        self._bus = bus if bus is not None else LocalBus()
        self._closed = False

    @property
    def bus(self) -> LocalBus:
        return self._bus

    def _check(self) -> None:
        if self._closed:
            raise TransportClosed("transport is closed")

    def _declare(self, kind: str, key: str, fn: Callable[..., Any] | None) -> _LocalEntry:
        self._check()
        e = _LocalEntry(self, kind, key, fn)
        self._bus._add(e)
        return e

    def put(self, key: str, payload: bytes) -> None:
        self._check()
        if "*" in key:
            raise ValueError(f"put needs a concrete key (got {key!r})")
        self._bus._put(key, bytes(payload))

    def subscribe(self, key_expr: str, handler: Handler) -> Subscription:
        return self._declare("sub", key_expr, handler)

    def declare_token(self, key: str) -> Token:
        return self._declare("token", key, None)

    def watch_liveliness(self, key_expr: str, on_change: LivelinessHandler) -> Subscription:
        return self._declare("live", key_expr, on_change)

    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription:
        return self._declare("query", key, handler)

    def get(self, key: str, timeout_s: float) -> bytes | None:
        self._check()
        return self._bus._get(key)

    def liveliness_get(self, key_expr: str, timeout_s: float) -> list[str]:
        self._check()
        return [e.key for e in self._bus._matching("token", key_expr)]

    def close(self) -> None:
        """Undeclare this handle's entities; its tokens are reported gone, as on a process death."""
        if self._closed:
            return
        self._closed = True
        with self._bus._lock:
            mine = [e for e in self._bus._entries if e.owner is self]
        for e in mine:
            self._bus._remove(e)

    def __enter__(self) -> LocalTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
