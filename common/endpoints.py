"""Zenoh endpoints and config files checked before a session opens, and Zenoh's errors in one line. Pure
except `load_config` and `config_files_missing` (they read files).

Zenoh accepts some malformed endpoints (``tcp/127.0.0.1`` without a port waits for a connection that
can never be made) and reports others with a Rust error that spans lines and names Rust source files.
`check_endpoint` refuses every endpoint the transports cannot use, naming it; `zenoh_error_text` turns
a Zenoh error into one line without source paths; `load_config` reads a json5 config the same way
(a syntax error, an unknown field, a malformed endpoint in it, a certificate file it names that does
not exist). `EndpointError` is bad input (a CLI exits 2), `ConnectError` a session that could not be
opened (nothing listening, refused credentials: exit 1).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

# protocols whose address is host:port (ws and quic as Zenoh 1.10 spells them)
HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")
PATH_ADDRESS = ("unixsock-stream", "unixpipe", "serial", "vsock")
DEFAULT_CONNECT_TIMEOUT_S = 5.0

_RUST_PATH = re.compile(r"\s+at /\S+?\.rs:\d+\.?")
_MSG = re.compile(r'msg: "((?:[^"\\]|\\.)*)"')
# the config files a json5 names: checked to exist (Zenoh would only time out on a missing one)
_FILE_KEYS = ("transport/link/tls/root_ca_certificate", "transport/link/tls/connect_certificate",
              "transport/link/tls/connect_private_key", "transport/link/tls/listen_certificate",
              "transport/link/tls/listen_private_key", "transport/auth/usrpwd/dictionary_file")


class EndpointError(ValueError):
    """A malformed endpoint or Zenoh config file (the message names it)."""


class ConnectError(RuntimeError):
    """A Zenoh session could not be opened: nothing answered in time, or the router refused it."""


def zenoh_error_text(exc: BaseException | str) -> str:
    """A Zenoh error as one line: the inner message of a wrapped error, no Rust source paths."""
    text = str(exc)
    inner = _MSG.search(text)
    if inner:
        text = inner.group(1).replace('\\"', '"')
    text = _RUST_PATH.sub("", text)
    pest = re.search(r"-->\s*(\d+):(\d+).*?=\s*(.+)$", text, re.S)  # a json5 syntax error, drawn over lines
    if pest:
        text = f"line {pest.group(1)}, column {pest.group(2)}: {pest.group(3).strip()}"
    return " ".join(text.split()).rstrip(".")


def check_endpoint(endpoint: Any, *, listen: bool = False) -> str:
    """``endpoint`` if Zenoh can use it (``<protocol>/<address>[?<metadata>][#<config>]``, a host:port
    address for tcp, udp, tls, quic and ws; port 0 only to ``listen``), else `EndpointError` naming it."""
    if not isinstance(endpoint, str) or not endpoint.strip():
        raise EndpointError(f"endpoint {endpoint!r}: empty; use e.g. tcp/127.0.0.1:7447")
    proto, slash, rest = endpoint.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not slash or not proto or not address:
        raise EndpointError(f"endpoint {endpoint!r}: use <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    if proto in PATH_ADDRESS:
        return endpoint
    if proto not in HOST_PORT:
        raise EndpointError(f"endpoint {endpoint!r}: unknown protocol {proto!r} (one of "
                            f"{', '.join(HOST_PORT + PATH_ADDRESS)})")
    host, colon, port = address.rpartition(":")
    if not colon or not host or host in ("[]",) or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise EndpointError(f"endpoint {endpoint!r}: the address must be host:port, e.g. {proto}/127.0.0.1:7447")
    if int(port) == 0 and not listen:
        raise EndpointError(f"endpoint {endpoint!r}: port 0 is only for listening")
    bracketed = host.startswith("[") and host.endswith("]")
    if host.startswith("[") != host.endswith("]") or (":" in host and not bracketed) or any(c.isspace() for c in host):
        raise EndpointError(f"endpoint {endpoint!r}: malformed host {host!r}")
    return endpoint


def check_endpoints(endpoints: Iterable[Any], *, listen: bool = False) -> list[str]:
    return [check_endpoint(e, listen=listen) for e in endpoints]


def config_endpoints(config: Any, section: str = "connect") -> list[str]:
    """The endpoints a `zenoh.Config` names under ``section`` (``connect`` or ``listen``; a router's
    per-mode map is flattened)."""
    try:
        value = json.loads(config.get_json(f"{section}/endpoints") or "[]")
    except Exception:  # a config without the section
        return []
    if isinstance(value, dict):
        return [e for v in value.values() for e in (v if isinstance(v, list) else [v])]
    return list(value or [])


def config_files_missing(config: Any, base: Path) -> list[str]:
    """``key path`` of every file a config names (certificates, keys, the usrpwd dictionary) that is
    not a readable file; relative paths count from ``base``."""
    missing = []
    for key in _FILE_KEYS:
        try:
            value = json.loads(config.get_json(key) or "null")
        except Exception:
            continue
        if isinstance(value, str) and value:
            path = Path(value) if Path(value).is_absolute() else base / value
            if not path.is_file():
                missing.append(f"{key.rsplit('/', 1)[-1]} {value}")
    return missing


def load_config(path: str | Path, *, section: str = "connect") -> Any:
    """A `zenoh.Config` from the json5 file ``path``; `EndpointError` naming the file for a missing
    or unreadable file, a syntax error, an unknown field, a malformed endpoint under ``section``, or a
    certificate/credentials file it names that is not there."""
    import zenoh

    p = Path(path)
    if not p.is_file():
        raise EndpointError(f"zenoh config {p}: no such file")
    try:
        config = zenoh.Config.from_file(str(p))
    except Exception as exc:  # zenoh.ZError
        raise EndpointError(f"zenoh config {p}: {zenoh_error_text(exc)}") from None
    try:
        check_endpoints(config_endpoints(config, section), listen=section == "listen")
    except EndpointError as exc:
        raise EndpointError(f"zenoh config {p}: {exc}") from None
    missing = config_files_missing(config, p.parent)
    if missing:
        raise EndpointError(f"zenoh config {p}: file not found: {'; '.join(missing)}")
    return config


def connect_failure(exc: BaseException, endpoints: list[str], timeout_s: float | None) -> ConnectError:
    """The `ConnectError` of a failed ``zenoh.open`` towards ``endpoints``."""
    text = zenoh_error_text(exc)
    where = ", ".join(endpoints) or "the configured endpoints"
    if "Timeout" in text and timeout_s is not None:
        return ConnectError(f"no Zenoh router answered at {where} within {timeout_s:g} s (is it running and "
                            "reachable, and does it accept these credentials?)")
    return ConnectError(f"cannot open a Zenoh session to {where}: {text}")


__all__ = ["DEFAULT_CONNECT_TIMEOUT_S", "ConnectError", "EndpointError", "check_endpoint", "check_endpoints",
           "config_endpoints", "config_files_missing", "connect_failure", "load_config", "zenoh_error_text"]
