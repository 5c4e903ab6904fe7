"""CurveZMQ keys of the operator's control socket: ``depthpilot keys DIR``.

The layout ``depthpilot keys DIR --operator NAME`` writes (pyzmq's certificate
files, ``zmq.auth.create_certificates``)::

    DIR/server.key             the server's public key: give it to every operator
    DIR/server.key_secret      the server's key pair: stays on the vehicle computer
    DIR/authorized/NAME.key    public keys the server accepts, one file per operator
    DIR/operators/NAME.key_secret   the operator's key pair: goes to NAME's machine
    DIR/operators/NAME.key

``depthpilot run --keys DIR`` reads ``server.key_secret`` and ``authorized/``;
``depthpilot status|arm|abort|land --keys DIR --operator NAME`` reads
``operators/NAME.key_secret`` and ``server.key``. Removing ``authorized/NAME.key``
revokes an operator (at the next start of ``depthpilot run``).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth

from app.errors import OperatorError, UsageError

__all__ = [
    "ClientKeys",
    "ServerKeys",
    "generate_keys",
    "load_client_keys",
    "load_server_keys",
    "keys_command",
]

SERVER_NAME = "server"
AUTHORIZED_DIR = "authorized"
OPERATORS_DIR = "operators"
DEFAULT_OPERATOR = "operator"

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass(frozen=True)
class ServerKeys:
    """What the control server needs for CURVE.

    Attributes
    ----------
    public_key, secret_key : bytes
        The server's Z85 key pair (40 bytes each).
    authorized : dict of bytes to str
        Z85 public key -> operator name (the key file's stem).
    """

    public_key: bytes
    secret_key: bytes
    authorized: dict[bytes, str]


@dataclass(frozen=True)
class ClientKeys:
    """What an operator's client needs for CURVE: its key pair and the server's public key."""

    public_key: bytes
    secret_key: bytes
    server_public_key: bytes


def _load(path: Path, need_secret: bool) -> tuple[bytes, bytes | None]:
    if not path.is_file():
        raise OperatorError(f"CURVE key file {path} not found (create the keys with `depthpilot keys DIR`)")
    try:
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError, UnicodeDecodeError) as err:
        raise OperatorError(f"CURVE key file {path} is not a key file: {err}") from None
    if public is None or len(public) != 40 or (need_secret and (secret is None or len(secret) != 40)):
        raise OperatorError(
            f"CURVE key file {path} has no {'secret' if need_secret else 'public'} key"
            f"{' (use the .key_secret file)' if need_secret else ''}"
        )
    return public, secret


def load_server_keys(secret_key_file: str | Path, authorized_keys_dir: str | Path) -> ServerKeys:
    """Read the server's key pair and the authorised operators' public keys.

    Raises
    ------
    OperatorError
        A file is missing or malformed, or the directory holds no key (then nobody
        could ever connect: refuse to start instead).
    """
    public, secret = _load(Path(secret_key_file), need_secret=True)
    assert secret is not None
    directory = Path(authorized_keys_dir)
    if not directory.is_dir():
        raise OperatorError(f"authorised operator keys: {directory} is not a directory")
    authorized: dict[bytes, str] = {}
    for path in sorted(directory.glob("*.key")):
        key, _ = _load(path, need_secret=False)
        authorized[key] = path.stem
    if not authorized:
        raise OperatorError(
            f"authorised operator keys: no *.key file in {directory}"
            " (add one with `depthpilot keys DIR --operator NAME`)"
        )
    return ServerKeys(public, secret, authorized)


def load_client_keys(keys_dir: str | Path, operator: str = DEFAULT_OPERATOR) -> ClientKeys:
    """Read an operator's key pair and the server's public key from a ``depthpilot keys`` directory."""
    base = Path(keys_dir)
    public, secret = _load(base / OPERATORS_DIR / f"{operator}.key_secret", need_secret=True)
    assert secret is not None
    server_public, _ = _load(base / f"{SERVER_NAME}.key", need_secret=False)
    return ClientKeys(public, secret, server_public)


def generate_keys(keys_dir: str | Path, operator: str = DEFAULT_OPERATOR) -> list[Path]:
    """Create the server key pair (unless present) and one operator's pair, authorised.

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    UsageError
        A bad operator name, or that operator exists already (keys are never overwritten).
    """
    if not _NAME.match(operator) or operator == SERVER_NAME:
        raise UsageError(f"operator name {operator!r}: use letters, digits, '.', '_' or '-' (not 'server')")
    base = Path(keys_dir)
    operators = base / OPERATORS_DIR
    authorized = base / AUTHORIZED_DIR
    if (operators / f"{operator}.key_secret").exists() or (authorized / f"{operator}.key").exists():
        raise UsageError(f"operator {operator!r} already has keys in {base}; keys are never overwritten")
    if base.exists() and not base.is_dir():
        raise UsageError(f"{base}: is a file, not a key directory")
    try:
        for d in (base, operators, authorized):
            d.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"{base}: cannot create the key directory ({err.strerror or err})") from None
    written: list[Path] = []
    if not (base / f"{SERVER_NAME}.key_secret").exists():
        pub, sec = zmq.auth.create_certificates(base, SERVER_NAME)
        written += [Path(pub), Path(sec)]
    pub, sec = zmq.auth.create_certificates(operators, operator)
    written += [Path(pub), Path(sec)]
    # the authorised copy holds only the public key (pyzmq writes it without the secret)
    authorized_file = authorized / f"{operator}.key"
    authorized_file.write_text(Path(pub).read_text())
    written.append(authorized_file)
    for path in written:
        if path.name.endswith(".key_secret"):
            os.chmod(path, 0o600)
    return written


def keys_command(keys_dir: str, operator: str = DEFAULT_OPERATOR) -> list[str]:
    """What ``depthpilot keys`` prints: one line per file written."""
    if not zmq.has("curve"):
        raise OperatorError("this libzmq was built without CURVE support")
    return [str(p) for p in generate_keys(keys_dir, operator)]
