"""Credentials and access control of a secured mesh, with zenoh's own mechanisms.

``swarm keys DIR --formation F`` (:func:`make_keys`) writes, every file mode 0600 in a
0700 directory:

- ``passwords.txt``: zenoh's usrpwd dictionary (``user:password`` lines), random passwords;
- ``router.json5``: a zenoh router config fragment: the usrpwd dictionary, the access
  control list (:func:`acl`), per-key size limits (zenoh's ``low_pass_filter``) and the
  router's TLS certificate and key for ``tls/`` endpoints;
- one client fragment per role: ``world.json5``, ``launcher.json5``, ``monitor.json5`` and
  ``uav-<id>.json5`` for each UAV, each a zenoh config (``zenoh.Config.from_file``
  accepts it) holding that role's user and password and, inline, the CA to verify the
  router by: the one file a role's host needs;
- ``ca.pem``, ``router-cert.pem``, ``router-key.pem``: a CA made for this set (its key is
  not kept) and the router's certificate, valid for ``localhost``, ``127.0.0.1`` and every
  ``--san`` name or address;
- ``keys.json``: what the set was made for (formation, ids, run), checked by its users.

Who may do what is :func:`acl` (docs/PROTOCOL.md, "Roles"): a UAV puts only its own
``uav/<id>/...`` keys and declares only its own token; the world alone puts ticks, poses,
obstacles and answers ``world/config``; only the world queries the launcher; a monitor
only subscribes and queries what is read-only. The router drops a denied message
silently (the sender sees no error).
"""

from __future__ import annotations

import base64
import datetime as dt
import ipaddress
import json
import os
import secrets
import socket
import ssl
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from swarm.core.errors import ConfigError
from swarm.core.formation import Formation

KEYS_FORMAT = 1
ROUTER_ROLE = "router"  # the user a router connects to another router of the mesh as
ROUTER_CN = "bearing-swarm router"  # the common name of the set's router certificate
ALL_RUNS = "*"
# every message kind of zenoh's ACL
_ALL = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
        "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
# the router drops larger samples before forwarding them (decoders check again)
SIZE_LIMITS = {"uav/*/state": 2048, "uav/*/cmd": 2048, "uav/*/pose": 2048,
               "uav/*/obstacles": 1 << 19, "uav/*/neighbors": 1 << 18, "uav/*/report": 1 << 17, "world/tick": 1 << 16,
               "group/*/poses": 1 << 23, "group/*/cmds": 1 << 21, "group/*/states": 1 << 21}


def uav_role(uid: int) -> str:
    return f"uav-{int(uid)}"


def group_role(ids: Sequence[int]) -> str:
    """The role of a process flying UAVs ``ids``: ``uav-<id>`` for one, ``uavs-3-5`` for
    several (composed agents: ``swarm agent --id 3,4,5``; ids named as
    :func:`swarm.wire.codec.group_key` names them)."""
    if len(ids) == 1:
        return uav_role(ids[0])
    from swarm.wire.codec import group_key  # the group's canonical name (ranges: 3-12)

    return "uavs-" + group_key(ids)


def roles(ids: Iterable[int], groups: Sequence[Sequence[int]] = ()) -> list[str]:
    return ["world", "launcher", "monitor", *(uav_role(u) for u in ids),
            *(group_role(g) for g in groups if len(g) > 1)]


def parse_ids(text: str, what: str = "--id") -> tuple[int, ...]:
    """``3``, ``3,4,5``, ``3-12`` or ``1-3,7``: the UAV ids, in the order given, each once
    (:class:`ConfigError` naming ``what`` otherwise)."""
    out: list[int] = []
    for part in str(text).split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo = int(a)
            hi = int(b) if sep else lo
        except ValueError:
            raise ConfigError(what, text, "expected ids like 3, 3,4,5 or 3-12") from None
        if lo < 0 or hi < lo or hi - lo >= 10_000:
            raise ConfigError(what, text, f"bad range {part.strip()!r}")
        out += range(lo, hi + 1)
    if len(set(out)) != len(out):
        raise ConfigError(what, text, "an id is named twice")
    return tuple(out)


def group_ids(ids: Sequence[int], k: int) -> list[tuple[int, ...]]:
    """``ids`` (formation order) in processes of ``k`` UAVs (the last one may have fewer)."""
    if k < 1:
        raise ConfigError("--agents-per-process", str(k), "must be at least 1")
    ids = [int(u) for u in ids]
    return [tuple(ids[j:j + k]) for j in range(0, len(ids), k)]


def _rule(rid: str, messages: Sequence[str], keys: Sequence[str],
          flows: Sequence[str] = ("ingress",)) -> dict[str, Any]:
    return {"id": rid, "messages": list(messages), "flows": list(flows), "permission": "allow",
            "key_exprs": list(keys)}


def acl(ids: Sequence[int], run: str = ALL_RUNS, groups: Sequence[Sequence[int]] = ()) -> dict[str, Any]:
    """The access control list of a mesh flying UAVs ``ids`` (run ``run``, ``*``: any):
    default deny; each role is allowed exactly what its part of the protocol needs; a
    group of several UAVs (a composed agent process) exactly what its UAVs' roles are."""
    p = f"swarm/{run}"
    rules = [
        # what any member receives: the router sends each only what it subscribed to,
        # asked for, or answers
        _rule("receive", _ALL, [f"{p}/**"], ("egress",)),
        # world
        _rule("world-put", ["put"], [f"{p}/uav/*/pose", f"{p}/uav/*/obstacles",
                                           f"{p}/uav/*/neighbors", f"{p}/world/tick", f"{p}/group/*/poses"]),
        _rule("world-token", ["liveliness_token"], [f"{p}/alive/world", f"{p}/alive/world-id/*"]),
        _rule("world-config", ["declare_queryable", "reply"], [f"{p}/world/config"]),
        _rule("world-watch", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
              [f"{p}/**"]),
        _rule("world-ask", ["query"], [f"{p}/launcher/**", f"{p}/agent/*/faults"]),
        # launcher
        _rule("launcher-answer", ["declare_queryable", "reply"], [f"{p}/launcher/**"]),
        _rule("launcher-watch", ["declare_liveliness_subscriber", "liveliness_query"], [f"{p}/alive/**"]),
        _rule("launcher-time", ["declare_subscriber"], [f"{p}/world/tick"]),
        # monitor: read only
        _rule("monitor-watch", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
              [f"{p}/**"]),
        _rule("monitor-ask", ["query"], [f"{p}/world/config"]),
        # every UAV: what it reads
        _rule("uav-read", ["declare_subscriber"], [f"{p}/world/tick", f"{p}/uav/*/state"]),
        _rule("uav-watch", ["declare_liveliness_subscriber", "liveliness_query"], [f"{p}/alive/**"]),
        _rule("uav-ask", ["query"], [f"{p}/world/config"]),
    ]
    # another router of the mesh (several routers): everything, both ways. The router that
    # listens knows it by its password (user ``router``); the one that connected knows the
    # listener by its TLS certificate, which only the set's routers hold
    rules.append(_rule("router-all", _ALL, [f"{p}/**"], ("ingress", "egress")))
    subjects = [{"id": r, "usernames": [r]} for r in roles(ids, groups)]
    subjects.append({"id": ROUTER_ROLE, "usernames": [ROUTER_ROLE]})
    subjects.append({"id": "router-cert", "cert_common_names": [ROUTER_CN]})
    policies = [
        {"id": "world", "rules": ["receive", "world-put", "world-token", "world-config", "world-watch",
                                  "world-ask"], "subjects": ["world"]},
        {"id": "launcher", "rules": ["receive", "launcher-answer", "launcher-watch", "launcher-time"],
         "subjects": ["launcher"]},
        {"id": ROUTER_ROLE, "rules": ["router-all"], "subjects": [ROUTER_ROLE, "router-cert"]},
        {"id": "monitor", "rules": ["receive", "monitor-watch", "monitor-ask"], "subjects": ["monitor"]},
    ]
    for u in ids:
        r = uav_role(u)
        rules += [
            _rule(f"{r}-put", ["put"], [f"{p}/uav/{u}/state", f"{p}/uav/{u}/cmd", f"{p}/uav/{u}/report",
                                        f"{p}/group/{u}/cmds", f"{p}/group/{u}/states"]),
            _rule(f"{r}-token", ["liveliness_token"], [f"{p}/alive/uav/{u}"]),
            _rule(f"{r}-own", ["declare_subscriber"], [f"{p}/uav/{u}/pose", f"{p}/uav/{u}/obstacles",
                                                               f"{p}/uav/{u}/neighbors", f"{p}/group/{u}/poses"]),
            _rule(f"{r}-faults", ["declare_queryable", "reply"], [f"{p}/agent/{u}/faults"]),
        ]
        policies.append({"id": r, "rules": ["receive", "uav-read", "uav-watch", "uav-ask", f"{r}-put",
                                            f"{r}-token", f"{r}-own", f"{r}-faults"], "subjects": [r]})
    for g in groups:
        if len(g) < 2:
            continue
        own = [f"{uav_role(u)}-{what}" for u in g for what in ("put", "token", "own", "faults")]
        r = group_role(g)
        gid = r.removeprefix("uavs-")  # the batched wire's key of this group
        rules += [_rule(f"{r}-batch-put", ["put"], [f"{p}/group/{gid}/cmds", f"{p}/group/{gid}/states"]),
                  _rule(f"{r}-batch-own", ["declare_subscriber"], [f"{p}/group/{gid}/poses"])]
        policies.append({"id": r, "rules": ["receive", "uav-read", "uav-watch", "uav-ask", *own,
                                            f"{r}-batch-put", f"{r}-batch-own"],
                         "subjects": [r]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def size_filter(run: str = ALL_RUNS) -> list[dict[str, Any]]:
    """zenoh's ``low_pass_filter`` entries: the router drops oversized samples of each kind."""
    return [{"id": f"size-{k.replace('/', '-').replace('*', 'x')}", "flows": ["ingress"],
             "messages": ["put"], "key_exprs": [f"swarm/{run}/{k}"], "size_limit": n}
            for k, n in SIZE_LIMITS.items()]


# ------------------------------------------------------------------ certificates
def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _sans(names: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for n in dict.fromkeys(["localhost", "127.0.0.1", *names]):
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return out


def make_tls(dir: Path, sans: Iterable[str] = (), days: int = 365) -> None:
    """A CA (its key discarded once it has signed) and the router's certificate and key."""
    now = dt.datetime.now(dt.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(_name("bearing-swarm CA")).issuer_name(_name("bearing-swarm CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder().subject_name(_name(ROUTER_CN)).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName(_sans(sans)), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    _private(dir / "ca.pem", ca.public_bytes(serialization.Encoding.PEM))
    _private(dir / "router-cert.pem", cert.public_bytes(serialization.Encoding.PEM))
    _private(dir / "router-key.pem", key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))


# ------------------------------------------------------------------ writing a set
def _private(path: Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` created with mode 0600 (never readable by others)."""
    raw = data.encode() if isinstance(data, str) else data
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(raw)
    os.chmod(path, 0o600)


def client_fragment(ca_pem: bytes, user: str, password: str) -> dict[str, Any]:
    """A client's config fragment, self-contained (the CA inline, base64): one file to copy
    to the host that runs the role, or to hand a service (systemd ``LoadCredential=``)."""
    return {"transport": {"auth": {"usrpwd": {"user": user, "password": password}},
                          "link": {"tls": {"root_ca_certificate_base64": base64.b64encode(ca_pem).decode()}}}}


def router_fragment(dir: Path, ids: Sequence[int], run: str, router_password: str,
                    groups: Sequence[Sequence[int]] = ()) -> dict[str, Any]:
    """A router's config: the clients' passwords, its certificate, and (several routers)
    the credentials it connects to the others with and the CA it checks them by."""
    return {"transport": {"auth": {"usrpwd": {"dictionary_file": str(dir / "passwords.txt"),
                                              "user": ROUTER_ROLE, "password": router_password}},
                          "link": {"tls": {"listen_certificate": str(dir / "router-cert.pem"),
                                           "listen_private_key": str(dir / "router-key.pem"),
                                           "root_ca_certificate": str(dir / "ca.pem")}}},
            "access_control": acl(ids, run, groups), "low_pass_filter": size_filter(run)}


def make_keys(dir: Path, f: Formation, *, run: str = ALL_RUNS, sans: Iterable[str] = (),
              groups: Sequence[Sequence[int]] = ()) -> Path:
    """Write the key set of formation ``f`` (run ``run``) into ``dir`` (created 0700, or an
    existing directory that holds no key set yet); returns ``dir``. ``groups``: UAVs flown
    by one composed agent process each, with a role of their own."""
    dir = Path(dir).resolve()
    if dir.exists() and not dir.is_dir():
        raise ConfigError(str(dir), "DIR", "exists and is not a directory")
    if (dir / "keys.json").exists():
        raise ConfigError(str(dir), "DIR", "already holds a key set: choose another directory")
    groups = [tuple(int(u) for u in g) for g in groups]
    for g in groups:
        if not set(g) <= {int(u) for u in f.ids}:
            raise ConfigError(str(dir), "groups", f"{list(g)} names UAVs not in formation {f.name}")
    try:
        dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(dir, 0o700)
        ids = [int(u) for u in f.ids]
        users = {r: secrets.token_hex(16) for r in roles(ids, groups)}
        router_pw = secrets.token_hex(16)
        _private(dir / "passwords.txt", "".join(f"{u}:{pw}\n" for u, pw in
                                                 [*users.items(), (ROUTER_ROLE, router_pw)]))
        make_tls(dir, sans)
        _private(dir / "router.json5", json.dumps(router_fragment(dir, ids, run, router_pw, groups), indent=1))
        ca_pem = (dir / "ca.pem").read_bytes()
        for user, pw in users.items():
            _private(dir / f"{user}.json5", json.dumps(client_fragment(ca_pem, user, pw), indent=1))
        _private(dir / "keys.json", json.dumps({"format": KEYS_FORMAT, "formation": f.name, "ids": ids,
                                                "run": run, "groups": [list(g) for g in groups if len(g) > 1]},
                                               indent=1))
    except OSError as e:
        raise ConfigError(str(dir), "DIR", f"cannot write the key set: {e.strerror or e}") from None
    return dir


# ------------------------------------------------------------------ reading
@dataclass(frozen=True)
class KeySet:
    """What ``keys.json`` says a key set was made for."""

    dir: Path
    formation: str
    ids: tuple[int, ...]
    run: str

    def check(self, f: Formation, run: str | None, what: str) -> None:
        """Refuse a set made for another formation (or another run)."""
        if tuple(int(u) for u in f.ids) != self.ids:
            raise ConfigError(str(self.dir), what, f"made for formation {self.formation} (ids "
                              f"{list(self.ids)}), not for {f.name} (ids {list(f.ids)})")
        if run is not None and self.run != ALL_RUNS and run != self.run:
            raise ConfigError(str(self.dir), what, f"made for run {self.run!r}, not {run!r}")


def load_keyset(dir: Path, what: str) -> KeySet:
    p = Path(dir) / "keys.json"
    try:
        d = json.loads(p.read_text())
        ids = tuple(int(u) for u in d["ids"])
        ks = KeySet(Path(dir).resolve(), str(d["formation"]), ids, str(d["run"]))
        if d.get("format") != KEYS_FORMAT:
            raise ValueError(f"format {d.get('format')!r}, this reads {KEYS_FORMAT}")
    except FileNotFoundError:
        raise ConfigError(str(dir), what, "no keys.json: not a key set of `swarm keys`") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(str(p), what, f"not a valid key set: {e}") from None
    return ks


@dataclass(frozen=True)
class Key:
    """A client's credentials: its zenoh config fragment, its user, the CA it trusts (PEM)."""

    path: Path
    user: str
    ca: bytes | None
    keyset: KeySet | None  # the set it belongs to, if it sits in one

    def config(self) -> zenoh.Config:
        return zenoh.Config.from_json5(self.path.read_text())


def load_key(path: Path, what: str = "--key", *, user: str | None = None) -> Key:
    """A key file, checked: a readable zenoh config with a usrpwd user and password (and
    ``user`` if given), its CA readable and a certificate. :class:`ConfigError` otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(str(path), what, "no such key file" if not path.exists() else "not a file")
    try:
        plain = json.loads(path.read_text())  # the files of `swarm keys` are JSON: checked first
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(str(path), what, f"cannot read it: {getattr(e, 'strerror', None) or e}") from None
    except ValueError:
        plain = None  # JSON5 beyond JSON: zenoh's parser judges it
    if isinstance(plain, dict):
        up = plain.get("transport", {}).get("auth", {}).get("usrpwd", {}) if isinstance(
            plain.get("transport"), dict) else {}
        if not (isinstance(up, dict) and isinstance(up.get("user"), str) and isinstance(up.get("password"), str)):
            raise ConfigError(str(path), what, "no usrpwd user and password in it")
    try:
        conf = zenoh.Config.from_json5(path.read_text())  # any file name (a systemd credential)
    except Exception as e:  # noqa: BLE001 - zenoh reports every parse error as ZError
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if first.startswith("Invalid configuration"):  # zenoh then prints the whole config
            first = "zenoh refuses it as a configuration"
        raise ConfigError(str(path), what, f"not a zenoh config: {first[:160]}") from None
    got = json.loads(conf.get_json("transport/auth/usrpwd/user") or "null")
    pw = json.loads(conf.get_json("transport/auth/usrpwd/password") or "null")
    if not isinstance(got, str) or not isinstance(pw, str) or not got or not pw:
        raise ConfigError(str(path), what, "no usrpwd user and password in it")
    if user is not None and got != user:
        raise ConfigError(str(path), what, f"the key of {got!r}, not of {user!r}")
    ca = _key_ca(conf, path, what)
    ks = load_keyset(path.parent, what) if (path.parent / "keys.json").exists() else None
    return Key(path.resolve(), got, ca, ks)


def _key_ca(conf: zenoh.Config, path: Path, what: str) -> bytes | None:
    """The CA (PEM) a client config trusts, inline or in a file, checked to be a certificate."""
    b64 = json.loads(conf.get_json("transport/link/tls/root_ca_certificate_base64") or "null")
    file = json.loads(conf.get_json("transport/link/tls/root_ca_certificate") or "null")
    try:
        if isinstance(b64, str) and b64:
            pem = base64.b64decode(b64, validate=True)
        elif isinstance(file, str) and file:
            pem = Path(file).read_bytes()
        else:
            return None
        x509.load_pem_x509_certificate(pem)
    except (OSError, ValueError) as e:
        raise ConfigError(str(path), what, f"its CA is not a readable certificate: {e}") from None
    return pem


def check_router_tls(endpoint: str, ca: bytes, src: str, what: str = "--key", timeout_s: float = 3.0) -> None:
    """For a ``tls/host:port`` endpoint: the router's certificate verifies against ``ca``
    (PEM; a clear error before zenoh's generic one). Unreachable routers are left to zenoh."""
    if not endpoint.startswith("tls/"):
        return
    host, _, port = endpoint[4:].split("#", 1)[0].rpartition(":")
    host = host.strip("[]")
    ctx = ssl.create_default_context(cadata=ca.decode("ascii", errors="replace"))
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s) as sock:
            with ctx.wrap_socket(sock, server_hostname=host):
                pass
    except ssl.SSLCertVerificationError as e:
        raise ConfigError(src, what, f"the router at {endpoint} has a certificate that does not "
                          f"verify against this CA: {e.verify_message}") from None
    except (OSError, ssl.SSLError):
        return


def diagnose_refusal(endpoints: Sequence[str], key: Key | None, what: str = "--key") -> None:
    """After ``zenoh.open`` failed: if a router is reachable on one of ``endpoints``, it
    refused this session (a bad key, or credentials on one side only): say so."""
    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        if proto not in ("tcp", "tls"):
            continue
        host, _, port = addr.split("#", 1)[0].rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
                pass
        except OSError:
            continue
        if key is None:
            raise ConfigError(ep, "--key", "the router refused this session: it runs with --secure; "
                              "give this process its key (swarm keys)")
        raise ConfigError(str(key.path), what, f"the router at {ep} refused {key.user!r}: a wrong key, "
                          "or a router without --secure")
