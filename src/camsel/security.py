"""Per-role credentials and Zenoh access-control rules for one run, derived from camsel.topology.

Zenoh already offers what a shared router needs: user/password authentication of every link
(``transport/auth/usrpwd``: the router checks a ``user:password`` dictionary file, a client sends
its own pair) and an access-control list on the router (``access_control``: rules per message type,
flow and key expression, bound to usernames), default deny. This module builds both for a run:

* users: ``camnode-<h>`` for every camnode process (``h`` = the lowest camera id it hosts),
  ``coordinator``, ``sim`` and ``operator`` (the launcher or a human operator's tools);
* send rules, exact keys: a role may put, answer queries on, or declare tokens on only the keys
  :data:`camsel.topology.ROUTES` lists it as the sender of, and a camnode process only its own
  (``tables/<h>``, ``rows/<h>``, ``host/<h>``, and ``voxels/<j>``, ``stats/camnode/<j>``,
  ``alive|ready/camnode/<j>`` for its cameras ``j``);
* receive rules: a role may subscribe to, query, or watch the tokens of the kinds it receives;
  a key addressed to one camnode process (a per-host kind the process does not send itself:
  ``input/<h>``, ``bundle/<h>``) only by that process, every other kind by wildcard (in the mesh
  exchange a process reads its neighbours' ``tables``, which it learns only at start-up);
* ``control``: the sim (which stops every node at the end of a take) and the operator;
* the operator may also read every key of the run (subscribe, query, watch tokens).

Anything else is denied by the router: a message an ACL denies is dropped there, silently.

Files written by :func:`generate` into one directory:
``router.json5`` (the router's config fragment: auth dictionary + ``access_control``),
``passwords.txt`` (the dictionary, ``user:password`` per line; stays on the router host) and
``<user>.json`` (one credentials file per user, ``{"user", "password", "run"}``) and, with TLS,
``ca.pem``, ``router.key`` and ``router.pem``. Every file is mode 0600: give each host only the
credentials files of the processes it runs (and ``ca.pem``).
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from camsel import topology, wire
from camsel.errors import InputError
from camsel.files import write_atomic

__all__ = ["OPERATOR", "ROUTER_FILE", "DICTIONARY_FILE", "camnode_user", "group_cameras",
           "users_for", "access_control", "generate", "load_credentials", "load_root_ca", "load_tls",
           "load_router_settings", "credentials_file", "run_of"]

OPERATOR = "operator"
ROUTER_FILE = "router.json5"
DICTIONARY_FILE = "passwords.txt"
CA_FILE, ROUTER_KEY, ROUTER_CERT = "ca.pem", "router.key", "router.pem"
_USER = re.compile(r"[A-Za-z0-9_.-]{1,64}")

# Zenoh ACL message types per primitive. The sender's ingress messages are what it may emit; the
# receiver's ingress messages are its declarations and queries; egress is what the router hands it.
_SEND = {"put": ["put"], "query": ["declare_queryable", "reply"], "token": ["liveliness_token"]}
_SEND_EGRESS = {"query": ["query"]}  # a queryable must be handed the queries it answers
_RECV = {"put": ["declare_subscriber"], "query": ["query"],
         "token": ["declare_liveliness_subscriber", "liveliness_query"]}
_RECV_EGRESS = {"put": ["put"], "query": ["reply"], "token": ["liveliness_token"]}
_DECLARATIONS = ["declare_subscriber", "declare_queryable"]
_READ_ALL = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
_READ_ALL_EGRESS = ["put", "reply", "liveliness_token"]


def camnode_user(host: int) -> str:
    """Username of the camnode process whose lowest camera id is ``host``."""
    return f"camnode-{int(host)}"


def group_cameras(cameras: Sequence[int], per_process: int = 1) -> list[list[int]]:
    """Camera ids (ascending) in camnode processes of ``per_process`` each, as launch and
    deploy/run-host.sh group them: consecutive chunks of the sorted ids."""
    if per_process < 1:
        raise InputError(f"--per-process must be >= 1, got {per_process}")
    ids = sorted(set(int(j) for j in cameras))
    return [ids[i:i + per_process] for i in range(0, len(ids), per_process)]


def users_for(processes: Iterable[Sequence[int]]) -> list[str]:
    """Every username of a run whose camnode processes host ``processes`` (lists of camera ids)."""
    return [camnode_user(min(p)) for p in processes] + ["coordinator", "sim", OPERATOR]


def _fill(template: str, prefix: str, host: str, cam: str, role_id: str) -> str:
    key = template.replace("<host>", host).replace("<cam>", cam).replace("<role>/<id>", role_id)
    return f"{prefix}/{key}"


def _send_keys(route: topology.Route, prefix: str, cams: Sequence[int] | None) -> list[str]:
    """The exact keys ``route``'s sender may emit: a camnode process only its own; the single
    coordinator and sim any id of their kind (they are the only senders of those kinds)."""
    if cams is None:  # coordinator / sim: one process of the role
        return [_fill(route.key, prefix, "*", "*", f"{route.sender}/*")]
    host = str(min(cams))
    if "<cam>" in route.key or "<role>/<id>" in route.key:
        return [_fill(route.key, prefix, host, str(j), f"camnode/{j}") for j in cams]
    return [_fill(route.key, prefix, host, "*", "")]


def _addressed(route: topology.Route) -> bool:
    """Whether ``route``'s key names the one camnode process it is sent to (``input/<host>``,
    ``bundle/<host>``: a per-host key a camnode receives but does not send)."""
    return "<host>" in route.key and route.sender != "camnode" and "camnode" in route.receivers


def _recv_key(route: topology.Route, prefix: str, cams: Sequence[int] | None = None,
              one_sender: bool = False) -> str:
    """The key expression ``route``'s receivers may read: the process's own key if the route is
    addressed to one camnode process (``cams``: its cameras); the sender's role's keys if the
    receiver asks only that role by this primitive (``one_sender``: a camnode queries the
    coordinator's report, not every camera's); else every id of the kind."""
    if cams is not None and _addressed(route):
        return _fill(route.key, prefix, str(min(cams)), "*", "**")
    if one_sender and "<role>/<id>" in route.key:
        return _fill(route.key, prefix, "*", "*", f"{route.sender}/*")
    return _fill(route.key, prefix, "*", "*", "**")


def _one_sender(role: str, exchange: str | None) -> set[tuple[str, str]]:
    """The (kind, primitive) pairs ``role`` queries from a single sender role (tokens and puts
    stay by kind: a role's presence wildcards cover every role)."""
    senders: dict[tuple[str, str], set[str]] = {}
    for r in topology.routes(exchange):
        if role in r.receivers and r.how == "query":
            senders.setdefault((r.kind, r.how), set()).add(r.sender)
    return {k for k, v in senders.items() if len(v) == 1}


def _rule(rules: list[dict[str, Any]], rid: str, messages: list[str], flow: str,
          keys: Iterable[str]) -> str:
    rules.append({"id": rid, "messages": messages, "flows": [flow], "permission": "allow",
                  "key_exprs": sorted(set(keys))})
    return rid


def _role_rules(rules: list[dict[str, Any]], rid: str, role: str, prefix: str,
                cams: Sequence[int] | None, exchange: str | None, send: bool,
                addressed: bool | None = None) -> list[str]:
    """Rules for the ``send`` (or receive) side of ``role``; rule ids start with ``rid``. On the
    receive side ``addressed`` True / False keeps only the routes addressed to one camnode
    process (:func:`_addressed`) / only the others; None keeps all."""
    by_msgs: dict[tuple[str, tuple[str, ...]], set[str]] = {}
    single = _one_sender(role, exchange)
    for r in topology.routes(exchange):
        if not send and addressed is not None and _addressed(r) != addressed:
            continue
        if send and r.sender == role:
            keys = _send_keys(r, prefix, cams)
            by_msgs.setdefault(("ingress", tuple(_SEND[r.how])), set()).update(keys)
            if r.how in _SEND_EGRESS:
                by_msgs.setdefault(("egress", tuple(_SEND_EGRESS[r.how])), set()).add(
                    _recv_key(r, prefix))
        elif not send and role in r.receivers:
            key = _recv_key(r, prefix, cams, (r.kind, r.how) in single)
            by_msgs.setdefault(("ingress", tuple(_RECV[r.how])), set()).add(key)
            by_msgs.setdefault(("egress", tuple(_RECV_EGRESS[r.how])), set()).add(key)
    return [_rule(rules, f"{rid}-{i}", list(msgs), flow, keys)
            for i, ((flow, msgs), keys) in enumerate(sorted(by_msgs.items()))]


def access_control(run: str, processes: Iterable[Sequence[int]],
                   exchange: str | None = None) -> dict[str, Any]:
    """The router's ``access_control`` object for run ``run`` whose camnode processes host
    ``processes`` (lists of camera ids), routes of ``exchange`` (both if None); default deny."""
    prefix = f"{wire.PREFIX}/{wire.check_run(run)}"
    procs = [sorted(set(int(j) for j in p)) for p in processes]
    if not procs or any(not p for p in procs):
        raise InputError("access control needs at least one camnode process with cameras")
    hosts = [p[0] for p in procs]
    if len(set(hosts)) != len(hosts) or len({j for p in procs for j in p}) != sum(map(len, procs)):
        raise InputError("a camera is in two camnode processes")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def subject(sid: str, names: list[str]) -> str:
        subjects.append({"id": sid, "usernames": names})
        return sid

    # A publisher only sends what some subscriber it was told about wants (write-side filtering):
    # every user must be handed the declarations of the run's subscribers and queryables. They
    # carry key expressions only, no data.
    everyone = subject("everyone", users_for(procs))
    policies.append({"rules": [_rule(rules, "declarations", _DECLARATIONS, "egress",
                                     [f"{prefix}/**"])], "subjects": [everyone]})
    # What every camnode process reads alike (trees, control, neighbours' tables, host and voxel
    # queries, tokens), then each process's own: its send keys and the keys addressed to it.
    cam_recv = _role_rules(rules, "camnode-recv", "camnode", prefix, None, exchange, send=False,
                           addressed=False)
    policies.append({"rules": cam_recv,
                     "subjects": [subject("camnodes", [camnode_user(h) for h in hosts])]})
    for cams in procs:
        user = camnode_user(cams[0])
        policies.append({"rules": _role_rules(rules, f"{user}-send", "camnode", prefix, cams,
                                              exchange, send=True)
                         + _role_rules(rules, f"{user}-recv", "camnode", prefix, cams, exchange,
                                       send=False, addressed=True),
                         "subjects": [subject(user, [user])]})
    for role in ("coordinator", "sim"):
        policies.append({"rules": _role_rules(rules, f"{role}-send", role, prefix, None, exchange, True)
                         + _role_rules(rules, f"{role}-recv", role, prefix, None, exchange, False),
                         "subjects": [subject(role, [role])]})
    control = _fill(next(r.key for r in topology.ROUTES if r.kind == "control"), prefix, "", "", "")
    policies.append({"rules": [_rule(rules, "operator-control", ["put"], "ingress", [control]),
                               _rule(rules, "operator-read", _READ_ALL, "ingress", [f"{prefix}/**"]),
                               _rule(rules, "operator-read-egress", _READ_ALL_EGRESS, "egress",
                                     [f"{prefix}/**"])],
                     "subjects": [subject(OPERATOR, [OPERATOR])]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _write_private(path: Path, text: str) -> None:
    # Created 0600 from the start (never world-readable for an instant); replaced if it exists.
    write_atomic(path, text, 0o600)


def credentials_file(auth_dir: str | Path, user: str) -> Path:
    """Path of ``user``'s credentials file in ``auth_dir``."""
    return Path(auth_dir) / f"{user}.json"


def _make_certs(d: Path, hosts: Sequence[str]) -> None:
    """A throw-away CA (its key deleted once it signed) and the router's key and certificate for
    ``hosts`` (IP addresses or DNS names: what clients put in their tls/ endpoints), by openssl."""
    openssl = shutil.which("openssl")
    if openssl is None:
        raise InputError("TLS needs the openssl command (apt-get install openssl)")
    san = ",".join(f"IP:{h}" if _is_ip(h) else f"DNS:{h}" for h in hosts)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        t = Path(tmp)
        (t / "ext.cnf").write_text(f"subjectAltName={san}\n")
        steps = [
            ["req", "-x509", *ec, "-keyout", str(t / "ca.key"), "-out", str(d / CA_FILE),
             "-days", "30", "-subj", "/CN=camsel-run-ca"],
            ["req", *ec, "-keyout", str(t / ROUTER_KEY), "-out", str(t / "router.csr"),
             "-subj", "/CN=camsel-router"],
            ["x509", "-req", "-in", str(t / "router.csr"), "-CA", str(d / CA_FILE), "-CAkey",
             str(t / "ca.key"), "-CAcreateserial", "-out", str(t / ROUTER_CERT), "-days", "30",
             "-extfile", str(t / "ext.cnf")],
        ]
        for args in steps:
            r = subprocess.run([openssl, *args], capture_output=True, text=True, check=False)
            if r.returncode != 0:
                last = (r.stderr.strip().splitlines() or ["failed"])[-1][:160]
                raise InputError(f"openssl {args[0]}: {last}")
        for name in (ROUTER_KEY, ROUTER_CERT):
            _write_private(d / name, (t / name).read_text())
    os.chmod(d / CA_FILE, 0o600)


def _is_ip(h: str) -> bool:
    try:
        ipaddress.ip_address(h)
    except ValueError:
        return False
    return True


def generate(auth_dir: str | Path, run: str, processes: Iterable[Sequence[int]],
             exchange: str | None = None, tls_hosts: Sequence[str] | None = None
             ) -> dict[str, Path]:
    """Write the router fragment, the password dictionary and one credentials file per user of
    run ``run`` into ``auth_dir`` (created 0700); return ``{user: credentials file}``.

    With ``tls_hosts`` (the router's addresses as clients reach it) also a CA certificate and the
    router's TLS key and certificate: links are then ``tls/HOST:PORT``, encrypted, and every
    client checks the router's certificate against the CA named in its credentials file.
    Passwords (and certificates) are fresh on every call: regenerate per run.
    """
    procs = [list(p) for p in processes]
    acl = access_control(run, procs, exchange)
    d = Path(auth_dir)
    try:
        d.mkdir(parents=True, exist_ok=True, mode=0o700)
        os.chmod(d, 0o700)
    except OSError as exc:
        raise InputError(f"cannot create auth directory {str(d)!r}: {exc.strerror}") from None
    if not os.access(d, os.W_OK):
        raise InputError(f"auth directory {str(d)!r} is not writable")
    passwords = {u: secrets.token_urlsafe(24) for u in users_for(procs)}
    dictionary = d / DICTIONARY_FILE
    _write_private(dictionary, "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    transport: dict[str, Any] = {"auth": {"usrpwd": {"dictionary_file": str(dictionary.resolve())}}}
    if tls_hosts:
        _make_certs(d, list(tls_hosts))
        transport["link"] = {"tls": {"listen_private_key": str((d / ROUTER_KEY).resolve()),
                                     "listen_certificate": str((d / ROUTER_CERT).resolve())}}
    else:  # no stale certificates of an earlier generation
        for name in (CA_FILE, ROUTER_KEY, ROUTER_CERT):
            (d / name).unlink(missing_ok=True)
    fragment = {"transport": transport, "access_control": acl}
    _write_private(d / ROUTER_FILE, "// camsel run " + run + ": zenoh router auth + ACL (camsel "
                   "secure); merge into a zenohd config or pass to camsel router --auth-dir\n"
                   + json.dumps(fragment, indent=1) + "\n")
    files = {}
    for u, p in passwords.items():
        files[u] = credentials_file(d, u)
        cred = {"user": u, "password": p, "run": run}
        if tls_hosts:
            cred["root_ca"] = CA_FILE  # relative to the credentials file: copy them together
        _write_private(files[u], json.dumps(cred) + "\n")
    return files


def load_credentials(path: str | Path) -> tuple[str, str]:
    """``(user, password)`` from a credentials file written by :func:`generate` (InputError,
    one line, if it is missing, unreadable or malformed)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"credentials file {str(p)!r} not found") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"cannot read credentials file {str(p)!r}: "
                         f"{getattr(exc, 'strerror', None) or type(exc).__name__}") from None
    user, password = (data.get("user"), data.get("password")) if isinstance(data, dict) else (None, None)
    if not (isinstance(user, str) and _USER.fullmatch(user) and isinstance(password, str)
            and password and ":" not in password and password.strip() == password):
        raise InputError(f"bad credentials file {str(p)!r}: need {{\"user\": ..., \"password\": ...}}")
    return user, password


def load_root_ca(path: str | Path) -> Path | None:
    """The CA certificate a credentials file names (``root_ca``, relative to the file), or None
    if the run has no TLS."""
    p = Path(path)
    try:
        ca = json.loads(p.read_text()).get("root_ca")
    except (OSError, ValueError, AttributeError):
        raise InputError(f"cannot read credentials file {str(p)!r}") from None
    if ca is None:
        return None
    f = (p.parent / str(ca)).resolve()
    if not f.is_file():
        raise InputError(f"credentials file {str(p)!r}: CA certificate {str(f)!r} not found")
    return f


def load_tls(auth_dir: str | Path) -> dict[str, str] | None:
    """The router's TLS key and certificate files in ``auth_dir`` (None if it has none)."""
    d = Path(auth_dir)
    key, cert = d / ROUTER_KEY, d / ROUTER_CERT
    if not (key.is_file() and cert.is_file()):
        return None
    return {"listen_private_key": str(key.resolve()), "listen_certificate": str(cert.resolve())}


def load_router_settings(auth_dir: str | Path) -> tuple[Path, dict[str, Any]]:
    """``(dictionary file, access_control)`` from the ``router.json5`` and ``passwords.txt`` in
    ``auth_dir`` (the dictionary is taken from the directory itself, so it may be moved)."""
    d = Path(auth_dir)
    dictionary, frag = d / DICTIONARY_FILE, d / ROUTER_FILE
    for f in (dictionary, frag):
        if not f.is_file():
            raise InputError(f"{str(f)!r} not found: generate it with camsel secure")
    try:
        text = "\n".join(line for line in frag.read_text().splitlines()
                         if not line.lstrip().startswith("//"))
        acl = json.loads(text)["access_control"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"bad router fragment {str(frag)!r}: {type(exc).__name__}") from None
    if not isinstance(acl, dict) or acl.get("enabled") is not True:
        raise InputError(f"bad router fragment {str(frag)!r}: access_control not enabled")
    return dictionary.resolve(), acl


def run_of(acl: dict[str, Any]) -> str:
    """The run id an ``access_control`` object of :func:`access_control` is for (from the
    operator's read rule, ``camsel/<run>/**``)."""
    for rule in acl.get("rules", []):
        if rule.get("id") == "operator-read" and rule.get("key_exprs"):
            prefix = str(rule["key_exprs"][0]).removesuffix("/**")
            return wire.check_run(prefix.removeprefix(f"{wire.PREFIX}/"))
    raise InputError("the router fragment has no operator rule: generate it with camsel secure")
