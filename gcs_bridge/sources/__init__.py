"""Convoy position sources for the track publisher: route files, the simulator's scenario,
a live MAVLink position and NMEA GGA/RMC from a GPS."""

from gcs_bridge.sources.base import ConvoySource, Fix, JumpGuard

__all__ = ["ConvoySource", "Fix", "JumpGuard"]
