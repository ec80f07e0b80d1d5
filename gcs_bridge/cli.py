"""``relay-gcs``: the ground side's tools."""

from __future__ import annotations

from collections.abc import Sequence

from companion.cliutil import dispatch

COMMANDS: dict[str, tuple[str, str]] = {}


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch("relay-gcs", "convoy-relay ground side", COMMANDS, argv)


if __name__ == "__main__":
    raise SystemExit(main())
