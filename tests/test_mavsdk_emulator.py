"""MAVSDK 4 (the native binding) as the independent client: it must see the emulator as a
healthy ArduPilot / PX4 autopilot, read telemetry, change modes, and run PX4 offboard."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio", reason="mavsdk 4.x not installed")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

from sim.autopilot.core import VehicleConfig  # noqa: E402
from sim.world import World  # noqa: E402

SPEEDUP = 4.0  # sim time runs 4x wall time; MAVSDK's own timeouts are wall-clock


async def _first(gen: AsyncIterator[Any], ok: Callable[[Any], bool], timeout_s: float) -> Any:
    async def inner() -> Any:
        async for x in gen:
            if ok(x):
                return x
        return None

    return await asyncio.wait_for(inner(), timeout_s)


async def _connect(world: World, tcp: bool = False) -> tuple[Mavsdk, Any]:
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    sv = world.vehicles[0]
    url = f"tcpout://127.0.0.1:{sv.tcp_port}" if tcp else f"udpout://127.0.0.1:{sv.udp_port}"
    await sdk.add_any_connection(url)
    system = await sdk.first_autopilot(10.0)
    assert system is not None, "MAVSDK found no autopilot"
    return sdk, system


def _world(personality: str) -> World:
    cfg = VehicleConfig(personality=personality, udp_port=0, tcp_port=0, start="air",
                        boot_delay_s=0.0)
    w = World([cfg], speedup=SPEEDUP)
    w.start()
    return w


def _mode(world: World) -> str:
    v = world.vehicles[0].vehicle
    return v.p.mode_name(v.mode)


def test_mavsdk_sees_healthy_ardupilot_reads_telemetry_and_changes_modes() -> None:
    async def main(world: World) -> None:
        _sdk, system = await _connect(world)
        tel = TelemetryAsync(system)
        assert await _first(tel.subscribe_health_all_ok(), bool, 10.0)
        pos = await _first(tel.subscribe_position(), lambda p: math.isfinite(p.latitude_deg), 5)
        home = world.vehicles[0].vehicle.cfg.home
        assert abs(pos.latitude_deg - home[0]) < 0.01 and abs(pos.longitude_deg - home[1]) < 0.01
        assert 90.0 < pos.relative_altitude_m < 110.0
        att = await _first(tel.subscribe_attitude_euler(), lambda a: math.isfinite(a.roll_deg), 5)
        v = world.vehicles[0].vehicle
        assert abs(att.roll_deg - math.degrees(v.state().roll_rad)) < 10.0
        assert await _first(tel.subscribe_armed(), bool, 5)
        assert await _first(tel.subscribe_in_air(), bool, 5)
        act = ActionAsync(system)
        await act.return_to_launch()
        assert await _first(tel.subscribe_flight_mode(),
                            lambda m: m == FlightMode.RETURN_TO_LAUNCH, 5)
        assert _mode(world) == "RTL"
        await act.hold()
        assert await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5)
        assert _mode(world) == "LOITER"

    with _world("ardupilot") as w:
        asyncio.run(asyncio.wait_for(main(w), 60.0))


def test_mavsdk_px4_offboard_attitude_then_offboard_loss_failsafe() -> None:
    async def main(world: World) -> None:
        _sdk, system = await _connect(world, tcp=True)
        tel = TelemetryAsync(system)
        assert await _first(tel.subscribe_health_all_ok(), bool, 10.0)
        assert await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5)
        off = OffboardAsync(system)
        await off.set_attitude(Attitude(20.0, 2.0, 0.0, 0.6))
        await off.start()
        assert await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5)
        assert _mode(world) == "OFFBOARD"
        # attitude setpoints are tracked (MAVSDK re-sends the last one at 20 Hz)
        att = await _first(tel.subscribe_attitude_euler(), lambda a: abs(a.roll_deg - 20) < 2,
                           5)
        assert abs(att.roll_deg - 20.0) < 2.0
        v = world.vehicles[0].vehicle
        assert abs(v.state().throttle - 0.6) < 0.02  # thrust is throttle
        # stop the stream without leaving offboard: the vehicle falls back to RTL
        off.destroy()
        assert await _first(tel.subscribe_flight_mode(),
                            lambda m: m == FlightMode.RETURN_TO_LAUNCH, 5)
        assert _mode(world) == "AUTO.RTL"

    with _world("px4") as w:
        asyncio.run(asyncio.wait_for(main(w), 60.0))
