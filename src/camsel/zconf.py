"""Zenoh configuration for camsel processes (SPEC §10): explicit endpoints, no scouting, ever.

Every config built or loaded here has multicast and gossip scouting off, so a process only talks
to the endpoints it was given. Default deployment: an :class:`EmbeddedRouter` (a zenoh session in
router mode inside one process) on ``tcp/127.0.0.1:<port>`` and every other process a client of it;
across hosts the same clients connect to a ``zenohd`` (``deploy/zenohd-multihost.json5``).
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path
from types import TracebackType

import zenoh

from camsel.errors import InputError
from camsel.security import load_credentials, load_root_ca, load_router_settings, load_tls

__all__ = ["DEFAULT_ENDPOINT", "check_endpoint", "free_port", "router_config", "client_config",
           "secure_router", "load_config", "EmbeddedRouter", "error_text", "open_error",
           "check_zenoh_runtime"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

_ENDPOINT = re.compile(r"(?:tcp|tls)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-]+):(?P<port>[0-9]{1,5})")
_HOSTNAME = re.compile(r"(?!-)[A-Za-z0-9\-]{1,63}(?<!-)(\.(?!-)[A-Za-z0-9\-]{1,63}(?<!-))*")


CONNECT_TIMEOUT_MS = 30_000  # how long a node keeps trying to reach its router at start-up


def check_endpoint(s: str) -> str:
    """Return ``s`` if it is ``tcp/HOST:PORT`` or ``tls/HOST:PORT`` (IPv4, ``[IPv6]`` or host
    name; port 1–65535).

    Raises InputError with a one-line message otherwise. Zenoh endpoint metadata (``#...``) and
    other protocols are refused on purpose: camsel deploys over TCP, or TLS over TCP (a secured
    run, :mod:`camsel.security`).
    """
    m = _ENDPOINT.fullmatch(s) if isinstance(s, str) else None
    if m is None:
        raise InputError(f"bad endpoint {str(s)[:80]!r}: expected tcp/HOST:PORT, "
                         f"e.g. {DEFAULT_ENDPOINT}")
    host, port = m["host"], int(m["port"])
    if not 1 <= port <= 65535:
        raise InputError(f"bad endpoint {s!r}: port {port} outside 1..65535")
    try:
        if host.startswith("["):
            ipaddress.IPv6Address(host[1:-1])
        elif host.replace(".", "").isdigit():
            ipaddress.IPv4Address(host)
        elif not _HOSTNAME.fullmatch(host):
            raise ValueError(host)
    except ValueError:
        raise InputError(f"bad endpoint {s!r}: {host!r} is not an IP address or host name"
                         ) from None
    return s


# zenoh's error text ends with its own source location ("... at /root/.cargo/.../orchestrator.rs:388."):
# of no use to a user, and it names the build machine's paths.
_SOURCE = re.compile(r"\s*\bat\s+\S+\.rs:\d+(:\d+)?\.?")


def error_text(exc: BaseException) -> str:
    """The first line of a zenoh error without zenoh's source paths, at most 160 characters."""
    text = str(exc).strip()
    first = _SOURCE.sub("", text.splitlines()[0]).strip() if text else ""
    return first[:160] or type(exc).__name__


# A session with nothing to listen on or connect to: opening it starts zenoh's runtime, which
# reads ZENOH_RUNTIME, and sends nothing anywhere.
_RUNTIME_PROBE = """import zenoh
c = zenoh.Config()
for key, value in (("mode", '"peer"'), ("listen/endpoints", "[]"), ("connect/endpoints", "[]"),
                   ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
    c.insert_json5(key, value)
zenoh.open(c).close()
"""
_RUNTIME_CHECKED = "CAMSEL_ZENOH_RUNTIME_CHECKED"  # the value a parent already checked
_SPANNED = re.compile(r"SpannedError \{ code: (?P<code>.*?), span: Span \{ start: Position \{ "
                      r"line: \d+, col: (?P<col>\d+)")


def check_zenoh_runtime() -> None:
    """InputError (one line) when ``ZENOH_RUNTIME`` is set and zenoh cannot read it: zenoh reads
    it at a process's first session and panics on a bad one, with a Rust backtrace, in every
    process. Checked once, in a child process (a fraction of a second, only when it is set); the
    children of a process that checked it inherit the answer."""
    value = os.environ.get("ZENOH_RUNTIME")
    if value is None or os.environ.get(_RUNTIME_CHECKED) == value:
        return
    try:
        r = subprocess.run([sys.executable, "-c", _RUNTIME_PROBE], capture_output=True, text=True,
                           timeout=60, stdin=subprocess.DEVNULL,
                           env={**os.environ, "RUST_BACKTRACE": "0"})
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise InputError(f"ZENOH_RUNTIME={value!r}: could not check it ({exc})") from None
    if r.returncode != 0:
        m = _SPANNED.search(r.stderr)
        why = (f"{m['code']} at character {m['col']}" if m else
               (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1][:160])
        raise InputError(f"ZENOH_RUNTIME={value!r}: zenoh cannot start with it ({why}); fix it "
                         "or unset it, e.g. ZENOH_RUNTIME='(rx: (worker_threads: 4))'")
    os.environ[_RUNTIME_CHECKED] = value


def _listening(endpoint: str, timeout_s: float = 0.5) -> bool:
    """Whether something accepts TCP connections at ``endpoint`` (``tcp|tls/HOST:PORT``)."""
    m = _ENDPOINT.fullmatch(endpoint)
    if m is None:
        return False
    try:
        with socket.create_connection((m["host"].strip("[]"), int(m["port"])), timeout_s):
            return True
    except OSError:
        return False


def open_error(endpoint: str, exc: BaseException, credentials: bool) -> InputError:
    """A one-line InputError for a client session on ``endpoint`` that zenoh could not open:
    nothing listening there, or a router that refused this session (a secured router refuses a
    session without its credentials or with other ones; an open router refuses credentials)."""
    if not _listening(endpoint):
        return InputError(f"cannot reach zenoh router {endpoint}: nothing accepts connections "
                          "there")
    if credentials:
        return InputError(f"zenoh router {endpoint} refused this session's credentials (not "
                          "the ones it was started with, or the router is open: then no "
                          f"credentials are needed): {error_text(exc)}")
    return InputError(f"zenoh router {endpoint} refused a session without credentials: its take "
                      "is secured (give the operator's, e.g. the take's DIR/auth/operator.json)")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on ``host`` (bind to port 0 and release it; racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def _no_scouting(conf: zenoh.Config) -> zenoh.Config:
    # SPEC §10: multicast scouting is always off; gossip off too, so peers are only ever learned
    # from explicit endpoints (no surprise connections to non-loopback addresses).
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    # A router or peer otherwise waits this long in open for scouting there is none of (500 ms).
    conf.insert_json5("scouting/delay", "0")
    return conf


def _base(mode: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    # Zenoh's shared-memory transport (on by default, for messages over 3 kB between processes
    # of one host) creates its 16 MB pool lazily: the first such messages of a session stalled
    # 9-14 ms in put, and the first frames of a take at N = 20 ran 37-61 ms against 8-20 ms
    # without it. A camsel receiver copies every payload into bytes anyway, and the steady CPU
    # per frame measured the same with it off (bench/README.md).
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return _no_scouting(conf)


def secure_router(conf: zenoh.Config, auth_dir: str | Path) -> zenoh.Config:
    """Add user/password authentication and the access-control list of ``auth_dir`` (written by
    :func:`camsel.security.generate`) to a router config: every link must then authenticate
    against the dictionary, and every message is checked against the rules (default deny)."""
    dictionary, acl = load_router_settings(auth_dir)
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dictionary)))
    conf.insert_json5("access_control", json.dumps(acl))
    tls = load_tls(auth_dir)  # the router's key and certificate, if the run has TLS
    for k, v in (tls or {}).items():
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    return conf


# Each side of a zenoh link declares the other dead after the *other's* lease without a packet
# (so the router drops a cut camera's tokens after the camera's lease, and the camera notices a
# dead router after the router's). 2 s (zenoh: 10 s) notices a cut link in 1.5-2 s; keep-alives
# every lease/4 = 0.5 s come from Rust threads, not the GIL, so a busy node still sends them.
LEASE_MS = 2_000
KEEP_ALIVE = 4
# A client whose router went away reconnects by itself forever and re-declares everything;
# zenoh retries after 1, 2, 4, 4 ... s; this caps it at 1 s, so a restarted router is rejoined
# within a second.
RECONNECT_RETRY = "{period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2}"


def _liveness(conf: zenoh.Config) -> None:
    conf.insert_json5("transport/link/tx/lease", json.dumps(LEASE_MS))
    conf.insert_json5("transport/link/tx/keep_alive", json.dumps(KEEP_ALIVE))
    conf.insert_json5("connect/retry", RECONNECT_RETRY)


def router_config(listen: list[str], auth_dir: str | Path | None = None) -> zenoh.Config:
    """Router-mode config listening on the given ``tcp/HOST:PORT`` endpoints, connecting nowhere;
    with ``auth_dir``, authenticated and access-controlled (:func:`secure_router`)."""
    if not listen:
        raise InputError("a router needs at least one listen endpoint")
    conf = _base("router")
    conf.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    conf.insert_json5("connect/endpoints", "[]")
    _liveness(conf)
    return conf if auth_dir is None else secure_router(conf, auth_dir)


def client_config(connect: list[str], timeout_ms: int | None = None, user: str | None = None,
                  password: str | None = None, auth_file: str | Path | None = None) -> zenoh.Config:
    """Client-mode config connecting to the given endpoints; listens nowhere.

    By default ``zenoh.open`` fails at once if no endpoint answers; ``timeout_ms`` makes it retry
    that long first (for a process started before its router). ``user``/``password``, or a
    credentials file ``auth_file`` (:func:`camsel.security.load_credentials`), authenticate the
    session to a secured router.
    """
    if not connect:
        raise InputError("a client needs at least one connect endpoint")
    root_ca = None
    if auth_file is not None:
        if user is not None or password is not None:
            raise InputError("give a credentials file or user/password, not both")
        user, password = load_credentials(auth_file)
        root_ca = load_root_ca(auth_file)
    if (user is None) != (password is None):
        raise InputError("user/password authentication needs both a user and a password")
    conf = _base("client")
    conf.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    conf.insert_json5("listen/endpoints", "[]")
    _liveness(conf)
    if timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", json.dumps(int(timeout_ms)))
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if root_ca is not None:  # tls/ endpoints: the router's certificate must be signed by it
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(root_ca)))
    return conf


def load_config(path: str | Path) -> zenoh.Config:
    """Config from a json5 file, with multicast and gossip scouting forced off (SPEC §10).

    Raises InputError (one line) if the file is missing or not a valid zenoh config.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"zenoh config {str(p)!r} not found")
    try:
        conf = zenoh.Config.from_file(str(p))
    except Exception as exc:  # noqa: BLE001 — zenoh raises ZError for every parse problem
        raise InputError(f"bad zenoh config {str(p)!r}: {error_text(exc)}") from None
    return _no_scouting(conf)


class EmbeddedRouter:
    """A zenoh router session inside this process, for one-host runs and tests.

    ``with EmbeddedRouter() as r:`` listens on ``tcp/<host>:<port>`` (a free port unless given);
    ``r.endpoint`` is what clients pass to :func:`client_config`; the session closes on exit.
    With ``auth_dir`` the router is secured (:func:`secure_router`), with ``tls`` it listens on
    ``tls/`` with the directory's certificate; its own session, inside the router, is not subject
    to the access-control list.
    """

    def __init__(self, host: str = "127.0.0.1", port: int | None = None, attempts: int = 5,
                 auth_dir: str | Path | None = None, tls: bool = False) -> None:
        self.host = host
        self.auth_dir = auth_dir
        if tls and (auth_dir is None or load_tls(auth_dir) is None):
            raise InputError("a TLS router needs an auth directory with its key and certificate")
        self.protocol = "tls" if tls else "tcp"
        self.port = port
        self.attempts = attempts if port is None else 1
        self.session: zenoh.Session | None = None

    @property
    def endpoint(self) -> str:
        """``tcp/<host>:<port>`` (``tls/`` with TLS) of the listening router (once entered)."""
        if self.port is None:
            raise RuntimeError("EmbeddedRouter not started")
        return f"{self.protocol}/{self.host}:{self.port}"

    def __enter__(self) -> EmbeddedRouter:
        last: Exception | None = None
        fixed = self.port
        for _ in range(self.attempts):
            # free_port() can race with another process grabbing the port: retry a few times.
            self.port = fixed if fixed is not None else free_port(self.host)
            try:
                self.session = zenoh.open(router_config([self.endpoint], self.auth_dir))
                return self
            except zenoh.ZError as exc:
                last = exc
        self.port = fixed
        first = error_text(last) if last else "unknown error"
        raise InputError(f"cannot start embedded zenoh router on {self.host}: {first}")

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Close the router session (idempotent)."""
        if self.session is not None:
            try:
                self.session.close()
            finally:
                self.session = None
