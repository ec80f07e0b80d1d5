"""``relay-companion``: the flight program and its tools."""

from __future__ import annotations

from collections.abc import Sequence

from companion.cliutil import dispatch

COMMANDS: dict[str, tuple[str, str]] = {
    "params": ("companion.commands.params_cmd", "validate a parameter file and print it"),
    "run": ("companion.commands.run_cmd", "fly: tables + convoy track in, NMPC at 2 Hz, MAVLink commands out"),
    "install-service": ("companion.commands.install_service_cmd", "install the systemd unit and /etc/convoy-relay skeleton"),
    "table-fetch": ("companion.commands.table_fetch_cmd", "fetch the orbit table from the GCS over Zenoh (verified, atomic)"),
    "preflight": ("companion.commands.preflight_cmd", "check params, table, solver, autopilot and Zenoh: fit to fly?"),
}


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch(
        "relay-companion", "convoy-relay companion (runs on the UAV's board)", COMMANDS, argv
    )


if __name__ == "__main__":
    raise SystemExit(main())
