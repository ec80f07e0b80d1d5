"""``relay-sim``: software-in-the-loop runs, scenarios and reports."""

from __future__ import annotations

from collections.abc import Sequence

from companion.cliutil import dispatch

COMMANDS: dict[str, tuple[str, str]] = {
    "vehicle": ("sim.commands.vehicle_cmd", "run emulated vehicles (JSBSim + ArduPlane/PX4 MAVLink emulator)"),
    "characterise": ("sim.commands.characterise_cmd", "step responses (speed, turn rate, climb) of the emulated UAV"),
    "mission": ("sim.commands.mission_cmd", "fly a case in SITL as separate processes and write its report"),
    "demo": ("sim.commands.demo_cmd", "make demo: build/reuse the table, fly Case 1 in SITL, report"),
    "run": ("sim.commands.run_cmd", "fly a case on the kinematic backend (NMPC or LVFG), print Table II figures"),
    "table": ("sim.commands.table_cmd", "Table II for NMPC and LVFG side by side (kinematic), Fig. 8-style plots"),
}


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch("relay-sim", "convoy-relay software-in-the-loop", COMMANDS, argv)


if __name__ == "__main__":
    raise SystemExit(main())
