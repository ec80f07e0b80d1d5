"""``relay-sim``: software-in-the-loop runs, scenarios and reports."""

from __future__ import annotations

from collections.abc import Sequence

from companion.cliutil import dispatch

COMMANDS: dict[str, tuple[str, str]] = {}


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch("relay-sim", "convoy-relay software-in-the-loop", COMMANDS, argv)


if __name__ == "__main__":
    raise SystemExit(main())
