"""The operator's control socket: a ZMQ REP server in the event loop, and its client.

Requests and replies are one JSON object each (one ZMQ frame, at most
:data:`MAX_REQUEST_BYTES`)::

    {"cmd": "status"}                      -> {"ok": true, "cmd": "status", "status": {...}}
    {"cmd": "arm"}                         -> {"ok": true, "cmd": "arm", ...}
    {"cmd": "abort", "policy": "hold"}     -> {"ok": true, "cmd": "abort", "policy": "hold", ...}
    {"cmd": "land"}                        -> {"ok": true, "cmd": "land", ...}
    anything else                          -> {"ok": false, "error": "...", "code": "bad_request"}

A request the flight refuses (arm while not waiting for it, abort after the end)
gets ``{"ok": false, "code": "refused", "error": "..."}``. No request, however
malformed, ends the server.

Security. The socket binds to loopback by default (``tcp://127.0.0.1:5570``). Any
other address needs CurveZMQ: the server's key pair and a directory of authorised
operator public keys (:mod:`app.runtime.keys`). A ZAP authenticator
(``zmq.auth.asyncio.AsyncioAuthenticator``) accepts only those keys; a client with
another key, or without CURVE, fails the handshake, so none of its messages ever
reaches the server (it can never arm), and the refusal is logged and counted
(:attr:`ControlServer.refused`).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Awaitable, Mapping, Protocol, TypeVar

import zmq
import zmq.asyncio
from zmq.auth.asyncio import AsyncioAuthenticator
from zmq.utils.monitor import parse_monitor_message, recv_monitor_message

from app.config import AbortPolicy, OperatorConfig
from app.errors import OperatorError, UsageError
from app.runtime.keys import ClientKeys, ServerKeys, load_server_keys

__all__ = [
    "COMMANDS",
    "DEFAULT_CONTROL_URL",
    "Controllable",
    "ControlClient",
    "ControlServer",
    "handle_request",
    "is_loopback_url",
    "parse_control_url",
    "serve_during",
    "server_keys_for",
]

log = logging.getLogger(__name__)

DEFAULT_CONTROL_URL = "tcp://127.0.0.1:5570"
COMMANDS = ("status", "arm", "abort", "land")
MAX_REQUEST_BYTES = 4096
ZAP_DOMAIN = "depthpilot"

T = TypeVar("T")


class Controllable(Protocol):
    """What the control server drives: :class:`app.runtime.supervisor.Supervisor`.

    Each method returns at once (an abort is started, not awaited) with a
    JSON-serialisable mapping, or raises :class:`OperatorError` to refuse.
    ``who`` names the requester (the operator key's name, or the peer address).
    """

    def operator_status(self) -> Mapping[str, Any]: ...

    def operator_arm(self, who: str) -> Mapping[str, Any]: ...

    def operator_abort(self, who: str, policy: AbortPolicy | None = None) -> Mapping[str, Any]: ...

    def operator_land(self, who: str) -> Mapping[str, Any]: ...


# --------------------------------------------------------------------------- addresses


def parse_control_url(url: str) -> tuple[str, int]:
    """``tcp://HOST:PORT`` -> (host, port); ``*`` and ``0`` are allowed for binding.

    Raises
    ------
    UsageError
        Not a ``tcp://HOST:PORT`` address.
    """
    if not isinstance(url, str) or not url.startswith("tcp://"):
        raise UsageError(f"control address {url!r}: expected tcp://HOST:PORT, e.g. {DEFAULT_CONTROL_URL}")
    rest = url[len("tcp://"):]
    host, sep, port_s = rest.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not (port_s == "*" or (port_s.isdigit() and int(port_s) <= 65535)):
        raise UsageError(f"control address {url!r}: expected tcp://HOST:PORT, e.g. {DEFAULT_CONTROL_URL}")
    return host, (0 if port_s == "*" else int(port_s))


def is_loopback_url(url: str) -> bool:
    """True when ``url``'s host is a loopback address (127.0.0.0/8, ::1, localhost)."""
    host, _ = parse_control_url(url)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # '*', an interface name or a host name: reachable from elsewhere
        return False


def server_keys_for(cfg: OperatorConfig) -> ServerKeys | None:
    """The CURVE keys ``cfg`` needs: None on loopback unless ``cfg.curve``.

    Raises
    ------
    UsageError
        CURVE is needed and the key paths are not given.
    OperatorError
        A key file or the authorised-keys directory is missing or malformed.
    """
    loopback = is_loopback_url(cfg.control_url)
    if loopback and not cfg.curve:
        return None
    if cfg.server_secret_key_file is None or cfg.authorized_keys_dir is None:
        why = "is not loopback" if not loopback else "has curve on"
        raise UsageError(
            f"control address {cfg.control_url} {why}: CurveZMQ needs the server's key pair and the"
            " authorised operator keys: --keys DIR (from `depthpilot keys DIR`), or"
            " operator.server_secret_key_file and operator.authorized_keys_dir in the mission"
        )
    return load_server_keys(cfg.server_secret_key_file, cfg.authorized_keys_dir)


# --------------------------------------------------------------------------- requests


def _error(code: str, message: str, cmd: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"ok": False, "code": code, "error": message}
    if cmd is not None:
        out["cmd"] = cmd
    return out


def handle_request(target: Controllable, raw: bytes, who: str) -> dict[str, Any]:
    """Parse one request, run it on ``target``; return the reply. Never raises.

    Parameters
    ----------
    raw : bytes
        The request frame (UTF-8 JSON object).
    who : str
        The requester, for the target's log.
    """
    if len(raw) > MAX_REQUEST_BYTES:
        return _error("bad_request", f"request of {len(raw)} bytes; at most {MAX_REQUEST_BYTES}")
    try:
        req = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        return _error("bad_request", f"request is not UTF-8 JSON: {err}")
    if not isinstance(req, dict):
        return _error("bad_request", f"request must be a JSON object like {{\"cmd\": \"status\"}}, got {type(req).__name__}")
    cmd = req.get("cmd")
    if not isinstance(cmd, str) or cmd not in COMMANDS:
        return _error("bad_request", f"'cmd' must be one of {', '.join(COMMANDS)}; got {cmd!r}")
    allowed = {"cmd", "policy"} if cmd == "abort" else {"cmd"}
    unknown = sorted(set(req) - allowed)
    if unknown:
        return _error("bad_request", f"unknown key(s) for {cmd}: {', '.join(map(str, unknown))}", cmd)
    try:
        if cmd == "status":
            return {"ok": True, "cmd": cmd, "status": dict(target.operator_status())}
        if cmd == "arm":
            return {"ok": True, "cmd": cmd, **target.operator_arm(who)}
        if cmd == "land":
            return {"ok": True, "cmd": cmd, **target.operator_land(who)}
        policy: AbortPolicy | None = None
        if "policy" in req:
            try:
                policy = AbortPolicy(req["policy"])
            except ValueError:
                choices = ", ".join(p.value for p in AbortPolicy)
                return _error("bad_request", f"'policy' must be one of {choices}; got {req['policy']!r}", cmd)
        return {"ok": True, "cmd": cmd, **target.operator_abort(who, policy)}
    except OperatorError as err:
        return _error("refused", str(err), cmd)
    except Exception as err:  # a bug in a handler must not take the control socket down
        log.error("control request %s failed", cmd, exc_info=err)
        return _error("internal", f"internal error: {type(err).__name__}: {err}", cmd)


# --------------------------------------------------------------------------- server


class _Authenticator(AsyncioAuthenticator):
    """ZAP handler that accepts only the authorised keys and logs every refusal."""

    def __init__(self, context: zmq.asyncio.Context, keys: ServerKeys, server: "ControlServer") -> None:
        super().__init__(context, log=logging.getLogger(__name__ + ".auth"))
        self._keys = keys
        self._server = server
        self._peer = "?"
        self.configure_curve_callback(domain=ZAP_DOMAIN, credentials_provider=self)

    async def handle_zap_message(self, msg: list[bytes]) -> None:
        # ZAP request frames (RFC 27): version, request id, domain, address, identity, mechanism, ...
        self._peer = msg[3].decode("utf-8", "replace") if len(msg) > 3 else "?"
        await super().handle_zap_message(msg)

    def callback(self, domain: str, key: bytes) -> bool:
        """pyzmq's credentials-provider hook: ``key`` is the client's Z85 public key."""
        if key in self._keys.authorized:
            log.info("control socket: operator %s connected from %s", self._keys.authorized[key], self._peer)
            return True
        self._server.refused += 1
        log.warning(
            "control socket: REFUSED a client from %s with an unknown CURVE key %s",
            self._peer,
            key.decode("ascii", "replace"),
        )
        return False

    def curve_user_id(self, client_public_key: bytes) -> str:
        # the ZMQ "User-Id" of each request: the operator's name
        from zmq.utils import z85

        return self._keys.authorized.get(z85.encode(client_public_key), "?")


class ControlServer:
    """The control socket of a running flight (REP, JSON), served in the event loop.

    Use as ``async with ControlServer(url, supervisor, keys) as server:`` (binds) and
    run :meth:`serve` as a task while the flight runs (:func:`serve_during`).

    Parameters
    ----------
    url : str
        Bind address ``tcp://HOST:PORT`` (``PORT`` may be ``*``: a free port; see
        :attr:`endpoint`).
    target : Controllable
    keys : ServerKeys or None
        CURVE keys; required unless ``url`` is loopback.
    fallback_url : str, optional
        Bound instead when ``url`` is in use (the built-in simulator's runs use a free
        loopback port then, so that runs can share a machine); None: in use is an error.
    """

    def __init__(
        self, url: str, target: Controllable, keys: ServerKeys | None = None, fallback_url: str | None = None
    ) -> None:
        parse_control_url(url)
        if keys is None and not is_loopback_url(url):
            raise UsageError(
                f"control address {url} is not loopback: binding it needs CurveZMQ keys"
                " (`depthpilot keys DIR`, then `depthpilot run --keys DIR`)"
            )
        self.url = url
        self.fallback_url = fallback_url
        self.target = target
        self.keys = keys
        self.endpoint: str | None = None
        self.requests = 0
        self.malformed = 0
        self.refused = 0
        self._ctx: zmq.asyncio.Context | None = None
        self._sock: zmq.asyncio.Socket | None = None
        self._auth: _Authenticator | None = None

    @property
    def curve(self) -> bool:
        """Whether clients must authenticate with CURVE."""
        return self.keys is not None

    async def __aenter__(self) -> "ControlServer":
        self.bind()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        self.close()

    def bind(self) -> str:
        """Open and bind the socket (from inside the event loop); return the bound endpoint.

        Raises
        ------
        OperatorError
            The address is in use or cannot be bound.
        """
        ctx = zmq.asyncio.Context()
        sock = ctx.socket(zmq.REP)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST_BYTES)  # larger: the peer is dropped
        if self.keys is not None:
            self._auth = _Authenticator(ctx, self.keys, self)
            self._auth.start()
            sock.curve_secretkey = self.keys.secret_key
            sock.curve_publickey = self.keys.public_key
            sock.curve_server = True
            sock.zap_domain = ZAP_DOMAIN.encode("ascii")
        try:
            try:
                sock.bind(self.url)
            except zmq.ZMQError as err:
                if err.errno != zmq.EADDRINUSE or self.fallback_url is None:
                    raise
                log.warning("control socket %s is in use; binding %s instead", self.url, self.fallback_url)
                sock.bind(self.fallback_url)
        except zmq.ZMQError as err:
            if self._auth is not None:
                self._auth.stop()
            sock.close()
            ctx.term()
            raise OperatorError(f"cannot bind the control socket {self.url}: {err.strerror}") from None
        self._ctx, self._sock = ctx, sock
        self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        log.info("control socket on %s (%s)", self.endpoint, "CURVE" if self.curve else "loopback, no CURVE")
        return self.endpoint

    def close(self) -> None:
        """Close the socket and the authenticator; safe to call twice."""
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None

    def _who(self, frame: zmq.Frame) -> str:
        if self.curve:
            try:
                return f"operator {frame.get('User-Id')}"
            except zmq.ZMQError:
                return "operator ?"
        try:
            return f"local client {frame.get('Peer-Address')}"
        except zmq.ZMQError:
            return "local client"

    async def serve(self) -> None:
        """Answer requests until cancelled; never ends on a bad request."""
        sock = self._sock
        if sock is None:
            raise OperatorError("control server: bind() before serve()")
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._watch_handshakes(sock), name="control handshakes")
            while True:
                frames = await sock.recv_multipart(copy=False)
                self.requests += 1
                if len(frames) != 1:
                    reply = _error("bad_request", f"a request is one frame of JSON, got {len(frames)} frames")
                else:
                    reply = handle_request(self.target, frames[0].bytes, self._who(frames[0]))
                if not reply["ok"] and reply["code"] == "bad_request":
                    self.malformed += 1
                    log.warning("control socket: malformed request: %s", reply["error"])
                await sock.send(json.dumps(reply, default=str).encode("utf-8"))

    async def _watch_handshakes(self, sock: zmq.asyncio.Socket) -> None:
        """Log clients refused before ZAP (no CURVE at all, or a broken handshake)."""
        events = zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
        monitor = sock.get_monitor_socket(events)
        try:
            while True:
                msg = parse_monitor_message(await monitor.recv_multipart())
                self.refused += 1
                log.warning(
                    "control socket: REFUSED a client on %s: handshake failed (%s)%s",
                    msg["endpoint"].decode("utf-8", "replace"),
                    _event_name(msg["event"]),
                    " - it did not authenticate with CURVE" if self.curve else "",
                )
        finally:
            try:
                sock.disable_monitor()
            except zmq.ZMQError:
                pass
            monitor.close(linger=0)


def _event_name(event: int) -> str:
    for name in ("HANDSHAKE_FAILED_PROTOCOL", "HANDSHAKE_FAILED_AUTH", "HANDSHAKE_FAILED_NO_DETAIL"):
        if event == getattr(zmq, "EVENT_" + name):
            return name.lower()
    return str(event)


async def serve_during(server: ControlServer, main: Awaitable[T]) -> T:
    """Serve ``server`` while awaiting ``main``; the server stops when ``main`` ends.

    If the server itself fails, ``main`` is cancelled (the supervisor then makes a
    safe stop): a flight never goes on without its operator control.
    """
    async with asyncio.TaskGroup() as tg:
        serving = tg.create_task(server.serve(), name="control server")
        try:
            return await main
        finally:
            serving.cancel()


# --------------------------------------------------------------------------- client


class ControlClient:
    """The operator side: one REQ socket per request, with a deadline.

    Parameters
    ----------
    url : str
        The server's ``tcp://HOST:PORT``.
    timeout_s : float
        How long to wait for the answer, seconds.
    keys : ClientKeys or None
        CURVE keys; required for a server that is not on loopback.
    """

    def __init__(self, url: str = DEFAULT_CONTROL_URL, *, timeout_s: float = 3.0, keys: ClientKeys | None = None) -> None:
        host, port = parse_control_url(url)
        if port == 0 or host == "*":
            raise UsageError(f"control address {url!r}: give the server's host and port")
        if keys is None and not is_loopback_url(url):
            raise UsageError(
                f"control address {url} is not loopback: the server requires CurveZMQ;"
                " give --keys DIR (from `depthpilot keys`)"
            )
        if not (math.isfinite(timeout_s) and 0 < timeout_s <= 3600):
            raise UsageError(f"the control timeout must be > 0 and at most 3600 s, got {timeout_s:g}")
        self.url = url
        self.timeout_s = float(timeout_s)
        self.keys = keys

    def request(self, cmd: str, **fields: Any) -> dict[str, Any]:
        """Send ``{"cmd": cmd, **fields}``; return the reply if it is ``ok``.

        Raises
        ------
        OperatorError
            Nothing listening, handshake refused, no answer in time, a malformed
            reply, or the server refused the request (its message).
        """
        reply = self.raw_request(json.dumps({"cmd": cmd, **fields}).encode("utf-8"))
        if not isinstance(reply, dict) or "ok" not in reply:
            raise OperatorError(f"malformed reply from {self.url}: {reply!r}")
        if not reply["ok"]:
            raise OperatorError(f"{cmd} refused: {reply.get('error', 'no reason given')}")
        return reply

    def raw_request(self, payload: bytes | list[bytes]) -> Any:
        """Send raw frames and return the decoded JSON reply (for tests of bad input)."""
        ctx = zmq.Context()
        sock = ctx.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        if self.keys is not None:
            sock.curve_secretkey = self.keys.secret_key
            sock.curve_publickey = self.keys.public_key
            sock.curve_serverkey = self.keys.server_public_key
        events = (
            zmq.EVENT_CONNECTED
            | zmq.EVENT_CONNECT_RETRIED
            | zmq.EVENT_HANDSHAKE_FAILED_AUTH
            | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
            | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
        )
        monitor = sock.get_monitor_socket(events)
        try:
            sock.connect(self.url)
            if isinstance(payload, list):
                sock.send_multipart(payload)
            else:
                sock.send(payload)
            poller = zmq.Poller()
            poller.register(sock, zmq.POLLIN)
            poller.register(monitor, zmq.POLLIN)
            deadline = time.monotonic() + self.timeout_s
            connected = False
            while True:
                remaining_ms = (deadline - time.monotonic()) * 1e3
                if remaining_ms <= 0:
                    raise OperatorError(
                        f"no answer from the control socket {self.url} within {self.timeout_s:g} s"
                        " (is `depthpilot run` running there?)"
                    )
                ready = dict(poller.poll(remaining_ms))
                if sock in ready:
                    data = sock.recv()
                    try:
                        return json.loads(data.decode("utf-8"))
                    except (UnicodeDecodeError, ValueError):
                        raise OperatorError(f"malformed reply from {self.url}: {data[:80]!r}") from None
                if monitor in ready:
                    event = recv_monitor_message(monitor)["event"]
                    if event == zmq.EVENT_CONNECTED:
                        connected = True
                    elif event == zmq.EVENT_CONNECT_RETRIED and not connected:
                        raise OperatorError(
                            f"nothing is listening on {self.url} (is `depthpilot run` running?)"
                        )
                    elif event == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                        raise OperatorError(
                            f"the control server at {self.url} refused this operator's key"
                            " (not in its authorised keys)"
                        )
                    elif event in (zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL, zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL):
                        hint = "does it use CURVE? then give --keys DIR" if self.keys is None else (
                            "wrong server key, or the server does not use CURVE"
                        )
                        raise OperatorError(f"handshake with the control server at {self.url} failed ({hint})")
        finally:
            sock.disable_monitor()
            monitor.close(linger=0)
            sock.close(linger=0)
            ctx.term()


# --------------------------------------------------------------------------- command line


def _status_lines(status: Mapping[str, Any]) -> list[str]:
    v = status.get("vehicle") or {}
    p = v.get("p_W_m") or [float("nan")] * 3
    lines = [
        f"mission   {status.get('mission')} ({status.get('name') or 'unnamed'})",
        f"phase     {status.get('phase')}" + ("  -- waiting for `depthpilot arm`" if status.get("waiting_for_arm") else ""),
        f"vehicle   mode {v.get('mode')}, {'armed' if v.get('armed') else 'disarmed'}, {v.get('landed_state')},"
        f" link {'up' if v.get('link_up') else 'DOWN'}",
        f"position  x {p[0]:.2f}  y {p[1]:.2f}  z {p[2]:.2f} m (F_W)",
        f"streaming {'yes' if status.get('streaming') else 'no'}; abort policy {status.get('abort_policy')}",
    ]
    if status.get("aborted_by"):
        lines.append(f"aborted   by {status['aborted_by']}")
    if status.get("outcome"):
        lines.append(f"outcome   {status['outcome']}")
    if status.get("failsafe"):
        lines.append(f"failsafe  {status['failsafe']}")
    depth = status.get("depth")
    if isinstance(depth, Mapping):
        lines.append("depth     " + ", ".join(f"{k} {v}" for k, v in depth.items()))
    return lines


def operator_command(args: Any) -> int:
    """What ``depthpilot status|arm|abort|land`` do; returns the exit code.

    Raises
    ------
    OperatorError
        No server, no answer, a refused key or request: the CLI prints one line.
    """
    from app.runtime.keys import load_client_keys

    try:
        keys = load_client_keys(args.keys, args.operator) if args.keys else None
    except OperatorError as err:
        raise UsageError(f"--keys {args.keys}: {err}") from None  # bad input, exit 2 as run's --keys
    client = ControlClient(args.control, timeout_s=args.timeout, keys=keys)
    fields: dict[str, Any] = {}
    if args.command == "abort" and args.policy is not None:
        fields["policy"] = args.policy
    reply = client.request(args.command, **fields)
    if args.command == "status":
        if args.json:
            print(json.dumps(reply["status"]))
        else:
            print("\n".join(_status_lines(reply["status"])))
        return 0
    if args.command == "arm":
        print("arm accepted: the mission arms and flies")
    else:
        print(f"{args.command} accepted: out of offboard, then {reply.get('policy', 'land')}"
              + (" (already aborting)" if reply.get("already") else ""))
    return 0
