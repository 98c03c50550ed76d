"""`neurotwin certs OUT_DIR`: the security kit of a multi-host fleet (issue 6).

One command writes everything the hosts need (deploy/README.md says which file goes where):

- a fleet CA and one certificate per role (``router``, ``cloud``, ``launcher``, ``monitor``,
  ``edge-<id>``), EC P-256, signed by the CA: ``<name>.pem`` + ``<name>-key.pem`` (mode 0600);
  the router's certificate names ``--router-host`` (and localhost / 127.0.0.1);
- ``credentials.txt``: the router's usrpwd dictionary (``user:password`` lines, random
  passwords, mode 0600), one user per role;
- ``router.json5``: mutual-TLS listen endpoint, usrpwd auth and the access control
  (`access_control`): default deny; only the cloud may put on ``uav/*/ref``; edge ``i`` only on
  its own ``uav/<i>/state``, ``sim/edge/<i>/**`` and liveliness token ``uav/<i>/alive``;
- ``cloud.json5``, ``launcher.json5``, ``monitor.json5``, ``edge-<id>.json5``: the client configs
  (router endpoint, user/password, certificates) for ``--zenoh-config``;
- ``fleet.key``: the key the cloud signs every reference with and the edges check (`common.auth`).

An existing kit is never overwritten by accident: `make_kit` refuses a folder that holds one unless
``force`` (then every file of the old kit goes, so no stale certificate stays), and `add_uavs` adds
edges to a kit with its own CA (new edge certificates, passwords and configs; the router's
credentials.txt and router.json5 rewritten for the new UAVs; every other file untouched).

The configs name files by absolute path under ``--install-dir`` (default: OUT_DIR), the folder
the kit will live in on the hosts (e.g. ``/etc/neurotwin``). The same files work with the
official ``zenohd -c router.json5``.

Why a dependency: the certificates are made with the ``cryptography`` package (no ``openssl``
binary needed on the machine that makes the kit; the same code on every OS).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common import auth

ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query"]
ROLES = ("cloud", "launcher", "monitor")
DEFAULT_PORT = 7447


# a folder holding any of these holds a kit
KIT_MARKERS = ("ca.pem", "ca-key.pem", "credentials.txt", "router.json5", "fleet.key", "cloud.json5")


class KitError(ValueError):
    """A kit that cannot be made or extended as asked (the message says why)."""


def edge_user(uav: int) -> str:
    return f"edge-{int(uav)}"


def _kit_files(out: Path) -> list[Path]:
    """Every file of a kit in ``out`` (what `make_kit` writes, for any UAVs)."""
    names = {*KIT_MARKERS, "credentials.txt"}
    found = [out / n for n in names if (out / n).exists()]
    for role in ("router", *ROLES, "edge-*"):
        found += [p for pattern in (f"{role}.pem", f"{role}-key.pem", f"{role}.json5") for p in out.glob(pattern)]
    return sorted(set(found))


# --------------------------------------------------------------------------- access control


def access_control(uavs: Iterable[int], *, tls: bool = True, fleet: str = "*") -> dict[str, Any]:
    """Zenoh 1.10 ``access_control`` section: default deny, per-role ingress allows.

    Every authenticated role may receive (egress) anything under ``neurotwin/**`` and subscribe,
    query and watch liveliness there; what a role may *send* (ingress) is its own keys only. With
    ``tls`` a subject must also present the certificate of its role (common name = user name).
    Rules apply to keys a rule key expression *includes*; ``fleet`` (default ``*``: any) is the
    fleet chunk of every key.
    """
    root = f"neurotwin/{fleet}"
    rules: list[dict[str, Any]] = [
        {"id": "receive", "permission": "allow", "flows": ["egress"], "messages": ALL_MESSAGES,
         "key_exprs": ["neurotwin/**"]},
        {"id": "observe", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"],
         "key_exprs": ["neurotwin/**"]},
        {"id": "cloud-send", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": [f"{root}/uav/*/ref", f"{root}/sim/cloud/**", f"{root}/sim/fate"]},
        {"id": "cloud-serve", "permission": "allow", "flows": ["ingress"], "messages": ["declare_queryable", "reply"],
         "key_exprs": [f"{root}/scenario"]},
        {"id": "cloud-alive", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
         "key_exprs": [f"{root}/cloud/alive"]},
        {"id": "launcher-send", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": [f"{root}/sim/tick", f"{root}/sim/fate", f"{root}/chaos/**"]},
    ]
    users = [*ROLES]
    policies: list[dict[str, Any]] = [
        {"id": "all-observe", "rules": ["receive", "observe"], "subjects": list(ROLES)},
        {"id": "cloud", "rules": ["cloud-send", "cloud-serve", "cloud-alive"], "subjects": ["cloud"]},
        {"id": "launcher", "rules": ["launcher-send"], "subjects": ["launcher"]},
    ]
    for uav in uavs:
        name = edge_user(uav)
        users.append(name)
        rules.append({"id": f"{name}-send", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                      "key_exprs": [f"{root}/uav/{uav}/state", f"{root}/sim/edge/{uav}/**", f"{root}/sim/fate"]})
        rules.append({"id": f"{name}-alive", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"], "key_exprs": [f"{root}/uav/{uav}/alive"]})
        policies[0]["subjects"].append(name)
        policies.append({"id": name, "rules": [f"{name}-send", f"{name}-alive"], "subjects": [name]})
    subjects = []
    for user in users:
        s: dict[str, Any] = {"id": user, "usernames": [user]}
        if tls:
            s["cert_common_names"] = [user]
        subjects.append(s)
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# --------------------------------------------------------------------------- configs


def router_config(uavs: Iterable[int], *, listen: list[str], install_dir: Path | None, tls: bool = True,
                  fleet: str = "*") -> dict[str, Any]:
    """The router json5 (as a dict): ``listen``, usrpwd with ``credentials.txt``, mTLS, ACL."""
    d = Path(install_dir) if install_dir is not None else None
    cfg: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(d / "credentials.txt") if d else "credentials.txt"}}},
        "access_control": access_control(uavs, tls=tls, fleet=fleet),
    }
    if tls:
        cfg["transport"]["link"] = {"tls": {
            "root_ca_certificate": str(d / "ca.pem"), "listen_certificate": str(d / "router.pem"),
            "listen_private_key": str(d / "router-key.pem"), "enable_mtls": True}}
    return cfg


def client_config(user: str, password: str, *, connect: list[str], install_dir: Path | None,
                  tls: bool = True) -> dict[str, Any]:
    """A client json5 (as a dict) for role ``user``: router endpoint, credentials, its certificate."""
    d = Path(install_dir) if install_dir is not None else None
    cfg: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": connect, "timeout_ms": -1,
                    "retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": password}}},
    }
    if tls:
        cfg["transport"]["link"] = {"tls": {
            "root_ca_certificate": str(d / "ca.pem"), "connect_certificate": str(d / f"{user}.pem"),
            "connect_private_key": str(d / f"{user}-key.pem"), "enable_mtls": True}}
    return cfg


def json5_text(cfg: dict[str, Any], comment: str) -> str:
    """``cfg`` as a commented json5 file (plain JSON is valid json5)."""
    head = "".join(f"// {line}\n" if line else "//\n" for line in comment.strip().splitlines())
    return head + json.dumps(cfg, indent=2) + "\n"


# --------------------------------------------------------------------------- certificates


def _write_private(path: Path, data: bytes) -> None:
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def make_ca(days: int = 825):
    """A self-signed CA (key, certificate) for the fleet."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    key = _key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "neurotwin fleet CA")])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


def make_cert(ca_key, ca_cert, common_name: str, hosts: Iterable[str] = (), days: int = 825):
    """A leaf (key, certificate) for ``common_name`` signed by the CA; ``hosts`` go in the SAN."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = _key()
    now = dt.datetime.now(dt.UTC)
    sans: list[x509.GeneralName] = []
    for h in dict.fromkeys([common_name, *hosts]):
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


# --------------------------------------------------------------------------- the kit


@dataclass
class Kit:
    out_dir: Path
    passwords: dict[str, str] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)

    def client(self, user: str) -> Path:
        return self.out_dir / f"{user}.json5"


def make_kit(out_dir: str | os.PathLike[str], uavs: Iterable[int], *, router_host: str = "127.0.0.1",
             port: int = DEFAULT_PORT, listen_host: str = "0.0.0.0", install_dir: str | os.PathLike[str] | None = None,
             tls: bool = True, days: int = 825, fleet: str = "*", force: bool = False) -> Kit:
    """Write the whole kit into ``out_dir`` (created). A folder that already holds a kit is refused
    (`KitError`) unless ``force``: then the old kit's files are removed first. See the module doc."""
    from cryptography.hazmat.primitives import serialization

    out = Path(out_dir)
    uavs = [int(u) for u in uavs]
    if not uavs or min(uavs) < 1:
        raise KitError("a kit needs at least one UAV (ids start at 1)")
    old = _kit_files(out) if out.is_dir() else []
    if old and not force:
        raise KitError(f"{out} already holds a kit ({', '.join(p.name for p in old[:3])}, ...): --force replaces it "
                       "(a new CA: every host needs the new files), --add-uavs adds UAVs to it with its CA")
    for p in old:
        p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    inst = Path(install_dir) if install_dir is not None else out.resolve()
    users = [*ROLES, *(edge_user(u) for u in uavs)]
    kit = Kit(out)
    scheme = "tls" if tls else "tcp"
    connect = [f"{scheme}/{router_host}:{port}"]
    if tls:
        ca_key, ca_cert = make_ca(days)
        pem = serialization.Encoding.PEM
        (out / "ca.pem").write_bytes(ca_cert.public_bytes(pem))
        _write_private(out / "ca-key.pem", _pem_key(ca_key))
        for name, hosts in [("router", [router_host, "localhost", "127.0.0.1"]), *((u, []) for u in users)]:
            key, cert = make_cert(ca_key, ca_cert, name, hosts, days)
            (out / f"{name}.pem").write_bytes(cert.public_bytes(pem))
            _write_private(out / f"{name}-key.pem", _pem_key(key))
            kit.files += [out / f"{name}.pem", out / f"{name}-key.pem"]
        kit.files += [out / "ca.pem", out / "ca-key.pem"]
    kit.passwords = {u: secrets.token_urlsafe(18) for u in users}
    _write_private(out / "credentials.txt", "".join(f"{u}:{p}\n" for u, p in kit.passwords.items()).encode())
    (out / "fleet.key").unlink(missing_ok=True)
    auth.write_key_file(out / "fleet.key")
    _write_router(out, uavs, listen=[f"{scheme}/{listen_host}:{port}"], inst=inst, tls=tls, fleet=fleet)
    kit.files += [out / "credentials.txt", out / "fleet.key", out / "router.json5"]
    for u in users:
        kit.files.append(_write_client(out, u, kit.passwords[u], connect=connect, inst=inst, tls=tls))
    return kit


def _write_router(out: Path, uavs: list[int], *, listen: list[str], inst: Path, tls: bool, fleet: str) -> None:
    rcfg = router_config(uavs, listen=listen, install_dir=inst, tls=tls, fleet=fleet)
    (out / "router.json5").write_text(json5_text(rcfg, f"""
NeuroTwin Zenoh router (neurotwin router --config router.json5, or zenohd -c router.json5).
Made by `neurotwin certs` for UAVs {_id_text(uavs)}; files under {inst}.
Access control: default deny; only the cloud may put on uav/*/ref; edge-<i> only on its own keys."""))


def _write_client(out: Path, user: str, password: str, *, connect: list[str], inst: Path, tls: bool) -> Path:
    path = out / f"{user}.json5"
    _write_private(path, json5_text(
        client_config(user, password, connect=connect, install_dir=inst, tls=tls),
        f"NeuroTwin Zenoh client config of role {user} (--zenoh-config). Holds its password: keep it 0600.",
    ).encode())
    return path


def _id_text(ids: list[int]) -> str:
    """``1..6`` for a run of ids, else a comma list."""
    ids = sorted(ids)
    if ids and ids == list(range(ids[0], ids[-1] + 1)):
        return f"{ids[0]}..{ids[-1]}" if len(ids) > 1 else str(ids[0])
    return ",".join(map(str, ids))


def _read_json(path: Path) -> dict[str, Any]:
    """A json5 file this module wrote (``//`` comment lines, then JSON)."""
    try:
        text = "".join(line for line in path.read_text(encoding="utf-8").splitlines(keepends=True)
                       if not line.lstrip().startswith("//"))
        return json.loads(text)
    except (OSError, ValueError) as exc:
        raise KitError(f"{path}: not a file `neurotwin certs` wrote ({exc})") from None


def kit_uavs(out_dir: str | os.PathLike[str]) -> list[int]:
    """The UAV ids of the kit in ``out_dir`` (its users ``edge-<id>`` in credentials.txt)."""
    return sorted(int(u.removeprefix("edge-")) for u in _passwords(Path(out_dir))
                  if u.startswith("edge-") and u.removeprefix("edge-").isdigit())


def _passwords(out: Path) -> dict[str, str]:
    try:
        lines = (out / "credentials.txt").read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise KitError(f"{out} holds no kit to add to ({exc.strerror}: credentials.txt)") from None
    return dict(line.split(":", 1) for line in lines if ":" in line)


def add_uavs(out_dir: str | os.PathLike[str], uavs: Iterable[int], *, days: int = 825) -> Kit:
    """Add edges ``uavs`` to the kit in ``out_dir`` with its CA: their certificates, passwords and
    configs; credentials.txt and router.json5 rewritten to let them in (restart the router with the
    new files); the CA, fleet key and every other file unchanged. The router endpoint, listen
    address, install folder, TLS and fleet are the kit's own. `KitError` for an id the kit has, or
    a TLS kit without its CA key (ca-key.pem, kept offline: copy it back to add UAVs)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    out = Path(out_dir)
    passwords = _passwords(out)
    have = kit_uavs(out)
    new = sorted({int(u) for u in uavs})
    if not new or new[0] < 1:
        raise KitError("--add-uavs: no UAV ids (ids start at 1)")
    dup = [u for u in new if u in have]
    if dup:
        raise KitError(f"--add-uavs: UAV {dup[0]} is already in the kit in {out} (it has {_id_text(have)})")
    router = _read_json(out / "router.json5")
    cloud = _read_json(out / "cloud.json5")
    tls = "link" in router.get("transport", {})
    inst = Path(router["transport"]["auth"]["usrpwd"]["dictionary_file"]).parent
    listen = list(router["listen"]["endpoints"])
    connect = list(cloud["connect"]["endpoints"])
    rule = next(r for r in router["access_control"]["rules"] if r["id"] == "cloud-send")
    fleet = rule["key_exprs"][0].split("/")[1]
    kit = Kit(out)
    if tls:
        if not (out / "ca-key.pem").is_file():
            raise KitError(f"{out / 'ca-key.pem'} is not there (kept offline?): copy it back to add UAVs with the "
                           "kit's CA")
        pem = serialization.Encoding.PEM
        ca_key = serialization.load_pem_private_key((out / "ca-key.pem").read_bytes(), password=None)
        ca_cert = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
        for u in new:
            name = edge_user(u)
            key, cert = make_cert(ca_key, ca_cert, name, (), days)
            (out / f"{name}.pem").write_bytes(cert.public_bytes(pem))
            _write_private(out / f"{name}-key.pem", _pem_key(key))
            kit.files += [out / f"{name}.pem", out / f"{name}-key.pem"]
    for u in new:
        passwords[edge_user(u)] = secrets.token_urlsafe(18)
    kit.passwords = passwords
    _write_private(out / "credentials.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()).encode())
    _write_router(out, sorted(have + new), listen=listen, inst=inst, tls=tls, fleet=fleet)
    kit.files += [out / "credentials.txt", out / "router.json5"]
    for u in new:
        kit.files.append(_write_client(out, edge_user(u), passwords[edge_user(u)], connect=connect, inst=inst,
                                       tls=tls))
    return kit


# --------------------------------------------------------------------------- the files in deploy/zenoh/

SHIPPED_INSTALL_DIR = Path("/etc/neurotwin")
SHIPPED_ROUTER_HOST = "neurotwin-router"
SHIPPED_UAVS = range(1, 7)  # flock6


def shipped_configs() -> dict[str, str]:
    """The text of every file in deploy/zenoh/ (tests check the files equal this): the kit's configs
    for flock6 installed in /etc/neurotwin, router host ``neurotwin-router``, placeholder passwords."""
    inst = SHIPPED_INSTALL_DIR
    connect = [f"tls/{SHIPPED_ROUTER_HOST}:{DEFAULT_PORT}"]
    note = ("Template: `neurotwin certs /etc/neurotwin --uavs 6 --router-host neurotwin-router` writes the real "
            "files\n(with certificates and random passwords) to copy to the hosts; see deploy/README.md.")
    out = {"router.json5": json5_text(
        router_config(SHIPPED_UAVS, listen=[f"tls/0.0.0.0:{DEFAULT_PORT}"], install_dir=inst),
        "NeuroTwin Zenoh router: `neurotwin router --config router.json5` or `zenohd -c router.json5`.\n"
        "Mutual TLS, user/password auth (credentials.txt), access control: default deny; only the cloud\n"
        "may put on uav/*/ref; edge-<i> only on uav/<i>/state, sim/edge/<i>/** and uav/<i>/alive.\n" + note)}
    for user, what in (("cloud", "the cloud service"), ("edge-1", "the edge agent of UAV 1 (edge-<i>.json5 per UAV)"),
                       ("launcher", "the lockstep clock and recorder"), ("monitor", "`neurotwin fleet status`")):
        name = "edge.json5" if user == "edge-1" else f"{user}.json5"
        out[name] = json5_text(client_config(user, "CHANGE-ME", connect=connect, install_dir=inst),
                               f"NeuroTwin Zenoh client config of {what} (--zenoh-config FILE).\n" + note)
    return out


def write_shipped(folder: str | os.PathLike[str]) -> None:
    """(Re)write deploy/zenoh/ from `shipped_configs` (maintainers: after changing the ACL)."""
    for name, text in shipped_configs().items():
        (Path(folder) / name).write_text(text, encoding="utf-8")


__all__ = ["Kit", "KitError", "access_control", "add_uavs", "kit_uavs",
           "client_config", "make_ca", "make_cert", "make_kit", "router_config"]
