"""``relay-gcs``: the ground side's tools."""

from __future__ import annotations

from collections.abc import Sequence

from companion.cliutil import dispatch

COMMANDS: dict[str, tuple[str, str]] = {
    "tables": ("gcs_bridge.commands.tables_cmd", "build orbit tables (GP per tile) and check their fidelity"),
    "table-serve": ("gcs_bridge.commands.table_serve_cmd", "serve an orbit table to the UAVs over Zenoh"),
    "convoy": ("gcs_bridge.commands.convoy_cmd", "publish the convoy track on Zenoh (route, case, MAVLink, NMEA)"),
    "no-fly": ("gcs_bridge.commands.no_fly_cmd", "publish a no-fly zone file to the companions (--gcs-no-fly), again on every change"),
    "monitor": ("gcs_bridge.commands.monitor_cmd", "serve the live operator monitor page on localhost"),
    "relay-point": ("gcs_bridge.commands.relay_point_cmd", "compute (and publish) the intermediate relay loiter point"),
    "feasible": ("gcs_bridge.commands.feasible_cmd", "feasible area and desired orbit at a convoy position (text/JSON + picture)"),
    "router": ("gcs_bridge.commands.router_cmd", "run the GCS's Zenoh router from a router config (TLS/mTLS, access control)"),
}


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch("relay-gcs", "convoy-relay ground side", COMMANDS, argv)


if __name__ == "__main__":
    raise SystemExit(main())
