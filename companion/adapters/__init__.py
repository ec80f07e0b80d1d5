"""Autopilot adapters: ArduPlane GUIDED and PX4 offboard behind one :class:`Adapter` protocol."""

from __future__ import annotations

from companion.adapters.ardupilot import ArduPlaneAdapter
from companion.adapters.base import Adapter, CommandRefused, Envelope, MavlinkPort, Sent
from companion.adapters.px4 import Px4Adapter
from companion.frames import GeoOrigin
from companion.params import Params


def make_adapter(
    autopilot: str,
    port: MavlinkPort,
    params: Params,
    origin: GeoOrigin,
    *,
    ardupilot_turn: str = "roll",
    ardupilot_climb: str = "altitude",
    px4_method: str = "attitude",
    px4_stream_hz: float = 10.0,
) -> Adapter:
    """The adapter for an autopilot kind ("ardupilot" or "px4")."""
    if autopilot == "ardupilot":
        return ArduPlaneAdapter(port, params, origin, turn=ardupilot_turn, climb=ardupilot_climb)
    if autopilot == "px4":
        return Px4Adapter(port, params, origin, method=px4_method, stream_hz=px4_stream_hz)
    raise ValueError(f"no adapter for autopilot {autopilot!r} (ardupilot or px4)")


__all__ = [
    "Adapter",
    "ArduPlaneAdapter",
    "CommandRefused",
    "Envelope",
    "MavlinkPort",
    "Px4Adapter",
    "Sent",
    "make_adapter",
]
