"""Operator control of a real flight: the fake PX4, the real mavsdk 4, the supervisor
and its control socket, driven by an operator client as ``depthpilot arm|abort`` do.

1. In one process (the fake PX4 in a thread, so the modes it goes through can be
   read): wait-arm on, status shows the wait and the vehicle disarmed, arm starts
   the mission, abort mid-flight takes the vehicle out of offboard at the autopilot
   (offboard -> hold -> land) and the run ends ``aborted`` on the ground.
2. ``depthpilot run --wait-arm`` as a process with the built-in simulator, and
   ``depthpilot status --json`` / ``depthpilot abort`` as processes: the run waits,
   the abort ends it ``aborted`` with exit code 1, and nothing flew.
"""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import pytest

from app.config import AbortPolicy, load_mission
from app.missions.base import Outcome
from app.runtime.operator import ControlClient, ControlServer, serve_during
from app.runtime.supervisor import Supervisor
from app.runtime.vehicle import MavsdkVehicle
from app.sim.fake_px4 import Px4Mode
from app.state import FlightMode

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.integration


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_wait_arm_then_arm_then_abort_mid_flight_leaves_offboard_and_lands(
    start_sim: Callable[..., Any], tmp_path: Path
) -> None:
    sim = start_sim(boot_delay_s=1.0)
    text = (ROOT / "missions" / "figure_eight.yaml").read_text().replace("laps: 2", "laps: 1")
    mission = tmp_path / "figure_eight.yaml"
    mission.write_text(text)
    cfg = load_mission(mission)
    vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{sim.port}")
    lines: list[str] = []
    sup = Supervisor(cfg, vehicle, progress=lines.append, wait_arm=True, abort_policy=AbortPolicy.LAND)
    server = ControlServer("tcp://127.0.0.1:*", sup)

    async def operator() -> tuple[Any, dict[str, Any], dict[str, Any], float]:
        client = ControlClient(server.endpoint or "", timeout_s=3.0)

        async def status() -> dict[str, Any]:
            return (await asyncio.to_thread(client.request, "status"))["status"]

        flight = asyncio.create_task(sup.run())
        async with asyncio.timeout(20.0):
            while (waiting := await status())["phase"] != "waiting_for_arm":
                await asyncio.sleep(0.05)
        await asyncio.sleep(1.5)  # past the autopilot's boot delay: it would arm if asked
        assert not sim.px4.armed, "the vehicle armed before the operator's arm"
        assert (await status())["waiting_for_arm"] is True
        await asyncio.to_thread(client.request, "arm")
        async with asyncio.timeout(25.0):
            while not ((s := await status())["phase"] in ("to_start", "running") and s["streaming"]):
                await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)  # mid-flight, following the plan in offboard
        flying = await status()
        t_abort = time.monotonic()
        await asyncio.to_thread(client.request, "abort")
        report = await asyncio.wait_for(flight, 30.0)
        return report, waiting, flying, t_abort

    async with server:
        report, waiting, flying, t_abort = await serve_during(server, operator())
    await vehicle.close()

    assert waiting["vehicle"]["armed"] is False
    assert flying["vehicle"]["mode"] == FlightMode.OFFBOARD.value and flying["vehicle"]["armed"] is True
    assert report.outcome is Outcome.ABORTED, (report, lines[-10:])
    assert report.report["abort_policy"] == "land"
    # at the autopilot: out of offboard at once (hold from MAVSDK's offboard.stop), then land
    after = [(sim.px4.t_boot + t, m) for t, m in sim.px4.mode_history if sim.px4.t_boot + t >= t_abort]
    assert [m for _, m in after][:2] == [Px4Mode.HOLD, Px4Mode.LAND], after
    assert after[0][0] - t_abort < 0.5
    assert not sim.px4.armed and sim.px4.sim.state.p_W[2] < 0.3  # landed and disarmed
    # no setpoint reached the autopilot's offboard controller after the abort left offboard
    assert sim.px4.mode != Px4Mode.OFFBOARD


def test_depthpilot_run_waits_for_arm_and_cli_abort_ends_it_aborted(tmp_path: Path) -> None:
    port = _free_tcp_port()
    url = f"tcp://127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "run", str(ROOT / "missions" / "figure_eight.yaml"), "--json",
         "--boot-delay", "1", "--wait-arm", "--control", url, "--log", str(tmp_path / "run")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )
    try:
        client = ControlClient(url, timeout_s=1.0)
        deadline = time.monotonic() + 30.0
        status: dict[str, Any] = {}
        while time.monotonic() < deadline:
            try:
                status = client.request("status")["status"]
            except Exception:  # noqa: BLE001 - the run is still starting
                status = {}
            if status.get("phase") == "waiting_for_arm":
                break
            time.sleep(0.1)
        assert status.get("phase") == "waiting_for_arm", status
        cli = [sys.executable, "-m", "app"]
        shown = subprocess.run([*cli, "status", "--json", "--control", url], capture_output=True, text=True,
                               timeout=30, cwd=ROOT)
        assert shown.returncode == 0, shown.stderr
        snap = json.loads(shown.stdout.strip().splitlines()[-1])
        assert snap["waiting_for_arm"] is True and snap["vehicle"]["armed"] is False
        aborted = subprocess.run([*cli, "abort", "--control", url], capture_output=True, text=True,
                                 timeout=30, cwd=ROOT)
        assert aborted.returncode == 0, aborted.stderr
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    result = json.loads([line for line in out.splitlines() if line.startswith("{")][-1])
    assert proc.returncode == 1
    assert result["outcome"] == "aborted", err[-2000:]
    assert result["aborted_in_phase"] == "waiting_for_arm"
    assert "armed" not in [line.strip() for line in err.splitlines()]  # the supervisor never armed
    # the run is over: its control socket is gone, and a client says so on one line
    gone = subprocess.run([*cli, "status", "--control", url, "--timeout", "1"], capture_output=True,
                          text=True, timeout=30, cwd=ROOT)
    assert gone.returncode != 0
    assert gone.stderr.strip().startswith("depthpilot: ") and len(gone.stderr.strip().splitlines()) == 1
