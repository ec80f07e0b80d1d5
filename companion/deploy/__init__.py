"""The systemd service and its configuration skeleton, and the code that installs them.

Files in this package (shipped as package data):
  ``relay-companion.service``    the unit (Type=notify, WatchdogSec, Restart=on-failure)
  ``companion.env``              EnvironmentFile: RELAY_PARAMS, RELAY_TABLE, RELAY_MAVLINK, ...
  ``zenoh.json5``                the companion's Zenoh config (endpoints to fill in)
  ``journald-convoy-relay.conf`` journald size caps (drop-in)

:func:`plan_install` says what ``relay-companion install-service`` writes; :func:`apply_plan`
writes it. ``root`` works like DESTDIR: paths *inside* the files are the final ones
(``/etc/convoy-relay/...``), only the place they are written to is moved, so a board image
can be staged in a folder (and tests install into a temporary one).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

UNIT_NAME = "relay-companion.service"
CONFIG_DIR = "/etc/convoy-relay"
UNIT_DIR = "/etc/systemd/system"
JOURNALD_DROPIN = "/etc/systemd/journald.conf.d/convoy-relay.conf"
TABLE_DIR = f"{CONFIG_DIR}/tables"


class InstallError(RuntimeError):
    """The service cannot be installed as asked; the message says why."""


@dataclass(frozen=True, slots=True)
class PlannedFile:
    final_path: str  # where it lives on the board (/etc/...)
    target: Path  # where it is written (root + final_path)
    content: str | None  # None: a directory
    mode: int
    action: str  # "write", "replace", "keep" (exists, config never overwritten), "mkdir"


def template(name: str) -> str:
    """A template file of this package, as text."""
    return resources.files(__package__).joinpath(name).read_text(encoding="utf-8")


def default_executable() -> str:
    """The ``relay-companion`` script next to this interpreter (a venv's bin/), else PATH."""
    sibling = Path(sys.executable).parent / "relay-companion"
    if sibling.is_file() and os.access(sibling, os.X_OK):
        return str(sibling)
    found = shutil.which("relay-companion")
    if found:
        return str(Path(found).resolve())
    raise InstallError(
        "cannot find the relay-companion executable next to this Python or on PATH; "
        "pass --bin /path/to/venv/bin/relay-companion"
    )


def render(name: str, bin_path: str, config_dir: str = CONFIG_DIR) -> str:
    return template(name).replace("@CONFIG_DIR@", config_dir).replace("@BIN@", bin_path)


def _under(root: Path, final: str) -> Path:
    return root / final.lstrip("/")


def plan_install(
    root: str | Path = "/",
    bin_path: str | None = None,
    params_file: str | Path | None = None,
    force_config: bool = False,
) -> list[PlannedFile]:
    """What an install into ``root`` writes. Config files that exist are kept unless
    ``force_config`` (the operator's edits are never lost silently); the unit and the
    journald drop-in are ours and always replaced."""
    root = Path(root)
    exe = bin_path or default_executable()
    if not Path(exe).is_absolute():
        raise InstallError(f"--bin must be an absolute path (systemd needs one), got {exe!r}")
    if params_file is None:
        from companion.params import ParamsError, default_params_path

        try:
            params_file = default_params_path()
        except ParamsError as exc:
            raise InstallError(f"{exc}; pass --params FILE to install one") from exc
    params_path = Path(params_file)
    try:
        params_text = params_path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InstallError(f"cannot read parameter file {params_path}: {exc}") from exc
    from companion.params import ParamsError, load_params

    try:
        load_params(params_path)
    except ParamsError as exc:
        raise InstallError(f"refusing to install an invalid parameter file: {exc}") from exc

    ours = [
        (f"{UNIT_DIR}/{UNIT_NAME}", render(UNIT_NAME, exe), 0o644),
        (JOURNALD_DROPIN, render("journald-convoy-relay.conf", exe), 0o644),
    ]
    config = [
        (f"{CONFIG_DIR}/companion.env", render("companion.env", exe), 0o644),
        (f"{CONFIG_DIR}/zenoh.json5", render("zenoh.json5", exe), 0o644),
        (f"{CONFIG_DIR}/params.toml", params_text, 0o644),
    ]
    plan: list[PlannedFile] = []
    for final, text, mode in ours:
        target = _under(root, final)
        plan.append(PlannedFile(final, target, text, mode, "replace" if target.exists() else "write"))
    for final, text, mode in config:
        target = _under(root, final)
        action = "write" if not target.exists() else ("replace" if force_config else "keep")
        plan.append(PlannedFile(final, target, text, mode, action))
    for final in (CONFIG_DIR, TABLE_DIR):
        target = _under(root, final)
        if not target.is_dir():
            plan.append(PlannedFile(final, target, None, 0o755, "mkdir"))
    return plan


def apply_plan(plan: list[PlannedFile]) -> None:
    """Write the plan: directories first, each file atomically (temp + fsync + rename)."""
    for f in sorted(plan, key=lambda f: f.content is not None):
        if f.action == "keep":
            continue
        tmp = f.target.with_name(f".{f.target.name}.tmp{os.getpid()}")
        try:
            if f.content is None:
                f.target.mkdir(parents=True, exist_ok=True)
                os.chmod(f.target, f.mode)
                continue
            f.target.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "w", encoding="utf-8") as fh:
                fh.write(f.content)
                fh.flush()
                os.fsync(fh.fileno())
            os.chmod(tmp, f.mode)
            os.replace(tmp, f.target)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            raise InstallError(f"cannot write {f.target}: {exc.strerror or exc}") from exc


def next_steps(root: Path) -> list[str]:
    steps = [
        f"edit {CONFIG_DIR}/companion.env (serial port, autopilot kind, map hash) and "
        f"{CONFIG_DIR}/zenoh.json5 (GCS endpoint)",
        f"put the orbit table at {TABLE_DIR}/orbit.table (copy it, or `relay-companion "
        "table-fetch`)",
        f"set -a; . {CONFIG_DIR}/companion.env; set +a; relay-companion preflight",
        "systemctl restart systemd-journald   # apply the journal size caps",
        "systemctl daemon-reload && systemctl enable --now relay-companion",
        "journalctl -u relay-companion -f     # watch it; `systemctl status relay-companion`",
    ]
    if str(root) != "/":
        steps.insert(0, f"(staged under {root}: copy that tree onto the board's / first)")
    return steps
