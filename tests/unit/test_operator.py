"""The operator's control socket: requests, bad input, loopback policy, CURVE, keys, client errors.

Real pyzmq sockets on loopback ports; the flight side is a recording stand-in for the
supervisor, or the real :class:`Supervisor` with a scripted vehicle link.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import stat
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq

from app.cli import main
from app.config import AbortPolicy, FigureEightMission, OperatorConfig
from app.errors import OperatorError, UsageError
from app.missions.base import Outcome
from app.runtime.keys import ClientKeys, generate_keys, load_client_keys, load_server_keys
from app.runtime.operator import (
    ControlClient,
    ControlServer,
    handle_request,
    is_loopback_url,
    serve_during,
    server_keys_for,
)
from app.runtime.supervisor import Supervisor
from app.state import FlightMode, LandedState, VehicleState


class Recorder:
    """Stands in for the supervisor: records what the control socket asked."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str, Any]] = []

    def operator_status(self) -> dict[str, Any]:
        self.calls.append(("status", "", None))
        return {"phase": "waiting_for_arm", "waiting_for_arm": True}

    def operator_arm(self, who: str) -> dict[str, Any]:
        self.calls.append(("arm", who, None))
        return {"phase": "waiting_for_arm"}

    def operator_abort(self, who: str, policy: AbortPolicy | None = None) -> dict[str, Any]:
        self.calls.append(("abort", who, policy))
        return {"policy": (policy or AbortPolicy.LAND).value}

    def operator_land(self, who: str) -> dict[str, Any]:
        self.calls.append(("land", who, None))
        raise OperatorError("the flight is already ending")


async def _with_server(server: ControlServer, body: Any) -> Any:
    async with server:
        return await serve_during(server, body())


# --------------------------------------------------------------------------- request parsing


@pytest.mark.parametrize(
    "raw, fragment",
    [
        (b"", "not UTF-8 JSON"),
        (b"\xff\xfe\x00garbage", "not UTF-8 JSON"),
        (b"{\"cmd\": ", "not UTF-8 JSON"),
        (b"[1, 2]", "must be a JSON object"),
        (b"\"arm\"", "must be a JSON object"),
        (b"{}", "'cmd' must be one of"),
        (b"{\"cmd\": \"fly\"}", "'cmd' must be one of"),
        (b"{\"cmd\": 7}", "'cmd' must be one of"),
        (b"{\"cmd\": \"arm\", \"force\": true}", "unknown key(s) for arm: force"),
        (b"{\"cmd\": \"abort\", \"policy\": \"explode\"}", "'policy' must be one of hold, land, return"),
        (b"{\"cmd\": \"status\", \"policy\": \"hold\"}", "unknown key(s) for status: policy"),
        (b"{\"cmd\": \"arm\"" + b" " * 5000 + b"}", "at most 4096"),
    ],
)
def test_malformed_request_gets_a_clear_error_and_reaches_nothing(raw: bytes, fragment: str) -> None:
    target = Recorder()
    reply = handle_request(target, raw, "test")
    assert reply["ok"] is False and reply["code"] == "bad_request"
    assert fragment in reply["error"]
    assert target.calls == []
    json.dumps(reply)  # always serialisable


def test_each_command_reaches_its_handler_with_the_requester() -> None:
    target = Recorder()
    assert handle_request(target, b'{"cmd": "status"}', "alice")["status"]["waiting_for_arm"] is True
    assert handle_request(target, b'{"cmd": "arm"}', "alice") == {"ok": True, "cmd": "arm", "phase": "waiting_for_arm"}
    assert handle_request(target, b'{"cmd": "abort", "policy": "hold"}', "bob")["policy"] == "hold"
    refused = handle_request(target, b'{"cmd": "land"}', "bob")
    assert refused == {"ok": False, "code": "refused", "error": "the flight is already ending", "cmd": "land"}
    assert target.calls == [
        ("status", "", None), ("arm", "alice", None), ("abort", "bob", AbortPolicy.HOLD), ("land", "bob", None)
    ]


def test_a_failing_handler_gives_an_internal_error_reply_not_an_exception() -> None:
    class Broken(Recorder):
        def operator_status(self) -> dict[str, Any]:
            raise ZeroDivisionError("boom")

    reply = handle_request(Broken(), b'{"cmd": "status"}', "x")
    assert reply["ok"] is False and reply["code"] == "internal" and "ZeroDivisionError: boom" in reply["error"]


# --------------------------------------------------------------------------- addresses and policy


@pytest.mark.parametrize(
    "url, loopback",
    [
        ("tcp://127.0.0.1:5570", True),
        ("tcp://127.0.0.2:5570", True),
        ("tcp://localhost:5570", True),
        ("tcp://[::1]:5570", True),
        ("tcp://0.0.0.0:5570", False),
        ("tcp://*:5570", False),
        ("tcp://192.168.1.20:5570", False),
        ("tcp://eth0:5570", False),
    ],
)
def test_loopback_is_told_from_the_address(url: str, loopback: bool) -> None:
    assert is_loopback_url(url) is loopback


@pytest.mark.parametrize("url", ["udp://127.0.0.1:5570", "tcp://127.0.0.1", "127.0.0.1:5570", "tcp://:5570", "tcp://h:99999"])
def test_a_malformed_control_address_is_a_usage_error(url: str) -> None:
    with pytest.raises(UsageError, match="expected tcp://HOST:PORT"):
        ControlServer(url, Recorder())


def test_binding_beyond_loopback_without_curve_keys_is_refused() -> None:
    with pytest.raises(UsageError, match="not loopback: binding it needs CurveZMQ keys"):
        ControlServer("tcp://0.0.0.0:5570", Recorder())
    with pytest.raises(UsageError, match="not loopback: CurveZMQ needs"):
        server_keys_for(OperatorConfig(control_url="tcp://0.0.0.0:5570"))
    with pytest.raises(UsageError, match="has curve on"):
        server_keys_for(OperatorConfig(curve=True))
    assert server_keys_for(OperatorConfig()) is None


def test_a_client_will_not_talk_to_a_remote_server_without_keys() -> None:
    with pytest.raises(UsageError, match="requires CurveZMQ"):
        ControlClient("tcp://10.0.0.5:5570")


# --------------------------------------------------------------------------- the server on a socket


async def test_loopback_server_answers_and_survives_garbage() -> None:
    target = Recorder()
    server = ControlServer("tcp://127.0.0.1:*", target)

    async def body() -> list[Any]:
        client = ControlClient(server.endpoint or "", timeout_s=2.0)
        out = [await asyncio.to_thread(client.raw_request, b"\x00\x01binary")]
        out.append(await asyncio.to_thread(client.raw_request, [b'{"cmd": "arm"}', b"extra frame"]))
        out.append(await asyncio.to_thread(client.request, "status"))
        out.append(await asyncio.to_thread(client.request, "arm"))
        with pytest.raises(OperatorError, match="land refused: the flight is already ending"):
            await asyncio.to_thread(client.request, "land")
        return out

    garbage, multipart, status, arm = await _with_server(server, body)
    assert garbage["ok"] is False and "not UTF-8 JSON" in garbage["error"]
    assert multipart["ok"] is False and "one frame" in multipart["error"]
    assert status["status"]["phase"] == "waiting_for_arm"
    assert arm["ok"] is True
    assert [c[0] for c in target.calls] == ["status", "arm", "land"]  # the garbage reached nothing
    assert target.calls[1][1].startswith("local client 127.0.0.1")
    assert server.malformed == 2


async def test_binding_a_port_in_use_is_a_clear_error_unless_a_fallback_is_given() -> None:
    first = ControlServer("tcp://127.0.0.1:*", Recorder())
    async with first:
        with pytest.raises(OperatorError, match=f"cannot bind the control socket {first.endpoint}"):
            ControlServer(first.endpoint or "", Recorder()).bind()
        second = ControlServer(first.endpoint or "", Recorder(), fallback_url="tcp://127.0.0.1:*")
        async with second:
            assert second.endpoint != first.endpoint


def test_client_with_no_server_fails_fast_with_one_line() -> None:
    port = _free_tcp_port()
    with pytest.raises(OperatorError, match=f"nothing is listening on tcp://127.0.0.1:{port}"):
        ControlClient(f"tcp://127.0.0.1:{port}", timeout_s=2.0).request("status")


def test_client_times_out_on_a_server_that_never_answers() -> None:
    ctx = zmq.Context()
    mute = ctx.socket(zmq.ROUTER)  # accepts the connection, never replies
    port = mute.bind_to_random_port("tcp://127.0.0.1")
    try:
        with pytest.raises(OperatorError, match="no answer from the control socket .* within 0.3 s"):
            ControlClient(f"tcp://127.0.0.1:{port}", timeout_s=0.3).request("status")
    finally:
        mute.close(linger=0)
        ctx.term()


def test_cli_prints_one_line_and_exits_nonzero_without_a_server(capsys: pytest.CaptureFixture[str]) -> None:
    port = _free_tcp_port()
    for cmd in (["status", "--json"], ["arm"], ["abort"], ["land"]):
        code = main([*cmd, "--control", f"tcp://127.0.0.1:{port}", "--timeout", "1"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code != 0
        assert err == [f"depthpilot: nothing is listening on tcp://127.0.0.1:{port} (is `depthpilot run` running?)"]


def test_an_operator_command_with_keys_that_are_not_there_is_bad_input(tmp_path, capsys) -> None:
    # exit 2 (bad input), as run --keys; no server is asked
    assert main(["arm", "--keys", str(tmp_path / "none"), "--control", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"depthpilot: --keys {tmp_path / 'none'}: CURVE key file ") and "not found" in err[0]


def _free_tcp_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --------------------------------------------------------------------------- CURVE


@pytest.fixture
def keys(tmp_path: Path) -> Path:
    generate_keys(tmp_path / "keys", "alice")
    generate_keys(tmp_path / "strangers", "mallory")  # a pair the server never authorised
    return tmp_path


def test_keys_command_writes_the_documented_layout_with_private_secrets(keys: Path) -> None:
    d = keys / "keys"
    for rel in ("server.key", "server.key_secret", "authorized/alice.key",
                "operators/alice.key", "operators/alice.key_secret"):
        assert (d / rel).is_file(), rel
    assert stat.S_IMODE(os.stat(d / "server.key_secret").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(d / "operators/alice.key_secret").st_mode) == 0o600
    assert "secret-key" not in (d / "authorized/alice.key").read_text()
    server = load_server_keys(d / "server.key_secret", d / "authorized")
    assert list(server.authorized.values()) == ["alice"]
    generate_keys(d, "bob")  # a second operator keeps the server pair
    assert load_server_keys(d / "server.key_secret", d / "authorized").public_key == server.public_key
    with pytest.raises(UsageError, match="already has keys"):
        generate_keys(d, "alice")
    (keys / "afile").write_text("x")
    with pytest.raises(UsageError, match="is a file, not a key directory"):
        generate_keys(keys / "afile", "carol")
    with pytest.raises(UsageError, match="cannot create the key directory"):
        generate_keys(keys / "afile" / "sub", "carol")


@pytest.mark.parametrize("timeout", [0.0, -1.0, float("inf"), float("nan"), 1e9])
def test_a_control_timeout_out_of_range_is_a_usage_error(timeout: float) -> None:
    with pytest.raises(UsageError, match="the control timeout must be > 0 and at most 3600 s"):
        ControlClient("tcp://127.0.0.1:5570", timeout_s=timeout)


def test_missing_or_bad_key_files_are_clear_errors(tmp_path: Path, keys: Path) -> None:
    d = keys / "keys"
    with pytest.raises(OperatorError, match="not found"):
        load_server_keys(tmp_path / "nope.key_secret", d / "authorized")
    with pytest.raises(OperatorError, match="use the .key_secret file"):
        load_server_keys(d / "server.key", d / "authorized")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(OperatorError, match="no \\*.key file"):
        load_server_keys(d / "server.key_secret", empty)
    bad = tmp_path / "bad.key_secret"
    bad.write_bytes(b"\x00\xff not a cert")
    with pytest.raises(OperatorError):
        load_server_keys(bad, d / "authorized")


async def test_curve_server_serves_an_authorised_operator_and_names_it(keys: Path) -> None:
    d = keys / "keys"
    target = Recorder()
    server = ControlServer("tcp://127.0.0.1:*", target, load_server_keys(d / "server.key_secret", d / "authorized"))

    async def body() -> Any:
        client = ControlClient(server.endpoint or "", timeout_s=3.0, keys=load_client_keys(d, "alice"))
        return await asyncio.to_thread(client.request, "arm")

    assert (await _with_server(server, body))["ok"] is True
    assert target.calls == [("arm", "operator alice", None)]


async def test_unknown_key_and_plain_clients_are_refused_logged_and_never_arm(
    keys: Path, caplog: pytest.LogCaptureFixture
) -> None:
    d = keys / "keys"
    target = Recorder()
    server_keys = load_server_keys(d / "server.key_secret", d / "authorized")
    server = ControlServer("tcp://127.0.0.1:*", target, server_keys)
    mallory = load_client_keys(keys / "strangers", "mallory")
    # mallory knows the server's public key but her own key is not authorised
    impostor = ClientKeys(mallory.public_key, mallory.secret_key, server_keys.public_key)

    async def body() -> list[str]:
        errors = []
        for client_keys in (impostor, None):
            client = ControlClient(server.endpoint or "", timeout_s=3.0, keys=client_keys)
            with pytest.raises(OperatorError) as err:
                await asyncio.to_thread(client.request, "arm")
            errors.append(str(err.value))
        await asyncio.sleep(0.2)  # the server's handshake monitor logs asynchronously
        return errors

    with caplog.at_level(logging.WARNING, logger="app.runtime.operator"):
        unknown, plain = await _with_server(server, body)
    assert "refused this operator's key" in unknown
    assert "handshake with the control server" in plain and "CURVE" in plain
    assert target.calls == []  # neither ever reached the flight: nobody armed
    assert server.refused >= 2
    refusals = [r.getMessage() for r in caplog.records if "REFUSED" in r.getMessage()]
    assert any(mallory.public_key.decode() in m for m in refusals)
    assert any("did not authenticate with CURVE" in m for m in refusals)


async def test_binding_all_interfaces_enforces_curve(keys: Path) -> None:
    d = keys / "keys"
    target = Recorder()
    cfg = OperatorConfig(
        control_url="tcp://0.0.0.0:0",
        server_secret_key_file=str(d / "server.key_secret"),
        authorized_keys_dir=str(d / "authorized"),
    )
    server_keys = server_keys_for(cfg)
    assert server_keys is not None
    server = ControlServer("tcp://0.0.0.0:*", target, server_keys)

    async def body() -> tuple[Any, str]:
        port = (server.endpoint or "").rsplit(":", 1)[1]
        url = f"tcp://127.0.0.1:{port}"
        ok = await asyncio.to_thread(ControlClient(url, timeout_s=3.0, keys=load_client_keys(d, "alice")).request, "status")
        with pytest.raises(OperatorError) as err:
            await asyncio.to_thread(ControlClient(url, timeout_s=3.0).request, "arm")
        return ok, str(err.value)

    ok, refused = await _with_server(server, body)
    assert ok["ok"] is True and "handshake" in refused
    assert [c[0] for c in target.calls] == ["status"]


# --------------------------------------------------------------------------- the supervisor's hooks


class ScriptedVehicle:
    """A vehicle link that answers at once and records the calls (no MAVLink)."""

    def __init__(self, takeoff_mode: FlightMode = FlightMode.HOLD) -> None:
        self.calls: list[str] = []
        self.armed = False
        self.connected = False
        self.mode = FlightMode.HOLD
        self.takeoff_mode = takeoff_mode  # what the autopilot reports once told to take off

    @property
    def state(self) -> VehicleState:
        import time

        return VehicleState(
            stamp_s=time.monotonic() if self.connected else 0.0, p_W=np.zeros(3), v_W=np.zeros(3), R_WB=np.eye(3),
            armed=self.armed, flight_mode=self.mode, landed_state=LandedState.ON_GROUND,
            link_up=self.connected, battery_fraction=1.0,
        )

    async def connect(self) -> None:
        self.calls.append("connect")
        self.connected = True

    async def wait_ready(self) -> None:
        self.calls.append("wait_ready")

    async def arm(self) -> None:
        self.calls.append("arm")
        self.armed = True

    async def disarm(self) -> None:
        self.calls.append("disarm")
        self.armed = False

    async def takeoff(self, altitude_m: float) -> None:
        self.calls.append("takeoff")
        self.mode = self.takeoff_mode
        await asyncio.sleep(3600)  # stays on the ground "taking off" until aborted

    def __getattr__(self, name: str) -> Any:
        async def other(*args: Any, **kwargs: Any) -> None:
            self.calls.append(name)

        return other


def _mission() -> FigureEightMission:
    return FigureEightMission(mission="figure_eight")


async def _wait_phase(sup: Supervisor, phase: str) -> None:
    async with asyncio.timeout(5.0):
        while sup.operator_status()["phase"] != phase:
            await asyncio.sleep(0.01)


async def test_wait_arm_runs_preflight_then_waits_and_abort_flies_nothing() -> None:
    vehicle = ScriptedVehicle()
    sup = Supervisor(_mission(), vehicle, wait_arm=True)
    run = asyncio.create_task(sup.run())
    await _wait_phase(sup, "waiting_for_arm")
    await asyncio.sleep(0.2)
    assert vehicle.calls == ["connect", "wait_ready"]  # preflight done, nothing armed
    assert sup.operator_status()["waiting_for_arm"] is True
    sup.operator_abort("test")
    report = await asyncio.wait_for(run, 5.0)
    assert report.outcome is Outcome.ABORTED
    assert report.report["aborted_in_phase"] == "waiting_for_arm"
    assert "arm" not in vehicle.calls


async def _taking_off(vehicle: ScriptedVehicle) -> tuple[Supervisor, asyncio.Task[Any]]:
    """A run waiting for the operator, armed by them, and in its takeoff (abort policy hold)."""
    sup = Supervisor(_mission(), vehicle, wait_arm=True, abort_policy=AbortPolicy.HOLD)
    run = asyncio.create_task(sup.run())
    await _wait_phase(sup, "waiting_for_arm")
    sup.operator_arm("test")
    async with asyncio.timeout(5.0):
        while "takeoff" not in vehicle.calls:
            await asyncio.sleep(0.01)
    return sup, run


async def test_operator_arm_starts_the_mission_and_abort_on_the_ground_disarms() -> None:
    vehicle = ScriptedVehicle()
    sup, run = await _taking_off(vehicle)
    with pytest.raises(OperatorError, match="not waiting for the operator's arm"):
        sup.operator_arm("test")
    assert sup.operator_abort("test")["policy"] == "hold"
    report = await asyncio.wait_for(run, 5.0)
    assert report.outcome is Outcome.ABORTED
    assert vehicle.calls[:3] == ["connect", "wait_ready", "arm"]
    assert "disarm" in vehicle.calls and not vehicle.armed
    with pytest.raises(OperatorError, match="already ending"):
        sup.operator_abort("test")


async def test_abort_in_the_first_moments_of_a_px4_takeoff_lands_instead_of_disarming() -> None:
    # PX4 reports ON_GROUND in TAKEOFF until its land detector sees the climb
    vehicle = ScriptedVehicle(takeoff_mode=FlightMode.TAKEOFF)
    sup, run = await _taking_off(vehicle)
    sup.operator_abort("test")
    report = await asyncio.wait_for(run, 5.0)
    assert report.outcome is Outcome.ABORTED
    assert "land" in vehicle.calls and "disarm" not in vehicle.calls


def test_arm_is_refused_when_the_run_did_not_ask_for_it() -> None:
    sup = Supervisor(_mission(), ScriptedVehicle(), wait_arm=False)
    with pytest.raises(OperatorError, match="started without --wait-arm"):
        sup.operator_arm("test")
