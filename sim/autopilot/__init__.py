"""Autopilot emulator: inner loops, shared vehicle logic, ArduPlane and PX4 personalities."""
