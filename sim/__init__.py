"""convoy-relay SITL harness: JSBSim vehicles, autopilot emulator, scenarios, metrics,
reports. Imports ``gcs_bridge`` and ``companion``."""
