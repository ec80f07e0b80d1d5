"""``--set SECTION.KEY=VALUE``: a mission's own parameter file, the base file with a few
values replaced (e.g. the NMPC's model time constants measured by ``relay-sim
characterise``). Every process of the mission then reads that file, so the companions fly
with exactly what the report says. Sections an orbit table depends on cannot be overridden
this way (the table would no longer match): use a parameter file and its own table.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

from companion.orbit_table import TABLE_PARAM_SECTIONS
from companion.params import ParamsError, load_params

_KEY = re.compile(r"^([a-z_]+)\.([a-z0-9_]+)=(.+)$")


def parse_override(text: str) -> tuple[str, str, str]:
    """``uav.tau_v_s=1.33`` -> ("uav", "tau_v_s", "1.33"); ValueError with the reason."""
    m = _KEY.match(text.strip())
    if m is None:
        raise ValueError(f"--set {text!r}: expected SECTION.KEY=VALUE, e.g. uav.tau_v_s=1.33")
    section, key, value = m.groups()
    if section in TABLE_PARAM_SECTIONS:
        raise ValueError(f"--set {text!r}: [{section}] shapes the orbit table; use a "
                         "parameter file (--params) and its own table instead")
    return section, key, value.strip()


def apply_overrides(base: Path, overrides: Sequence[str], out: Path) -> Path:
    """Write ``out``: ``base`` with each ``SECTION.KEY=VALUE`` replaced; validated."""
    lines = base.read_text().splitlines()
    for text in overrides:
        section, key, value = parse_override(text)
        current = None
        hit = False
        for i, line in enumerate(lines):
            head = re.match(r"^\s*\[([^\]]+)\]\s*(#.*)?$", line)
            if head:
                current = head.group(1).strip()
                continue
            if current == section and re.match(rf"^\s*{key}\s*=", line):
                lines[i] = f"{key} = {value}    # --set {section}.{key}"
                hit = True
                break
        if not hit:
            raise ValueError(f"--set {text!r}: no key {key!r} in [{section}] of {base}")
    out.write_text("\n".join(lines) + "\n")
    try:
        load_params(out)
    except ParamsError as exc:
        raise ValueError(f"--set {', '.join(overrides)}: {exc}") from None
    return out
