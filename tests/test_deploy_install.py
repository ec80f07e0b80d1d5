"""`relay-companion install-service` into a temporary prefix, and the unit it writes."""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from companion import deploy
from companion.cli import main
from companion.params import load_default_params
from tests.deploy_support import expand_exec, read_env_file

BIN = sys.executable  # any absolute executable stands in for relay-companion


def install(tmp_path: Path, *extra: str) -> int:
    return main(["install-service", "--prefix", str(tmp_path), "--bin", BIN, *extra])


def read_unit(text: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read_string(text)
    return cp


def test_dry_run_writes_nothing(tmp_path, capsys):
    assert install(tmp_path, "--dry-run") == 0
    out = capsys.readouterr().out
    assert "dry run: nothing written" in out and "Type=notify" in out
    assert list(tmp_path.iterdir()) == []


def test_install_into_prefix_writes_unit_and_config_skeleton(tmp_path, capsys):
    assert install(tmp_path) == 0
    out = capsys.readouterr().out
    assert "systemctl daemon-reload" in out and "preflight" in out
    unit_path = tmp_path / "etc/systemd/system/relay-companion.service"
    unit = read_unit(unit_path.read_text())
    svc = unit["Service"]
    assert svc["Type"] == "notify"
    assert svc["Restart"] == "on-failure"
    assert svc["StandardOutput"] == "journal" and svc["StandardError"] == "journal"
    assert svc["EnvironmentFile"] == "/etc/convoy-relay/companion.env"  # final path, not prefix
    assert svc["ExecStart"].startswith(f"{BIN} run ")
    assert str(tmp_path) not in unit_path.read_text()
    # The only thing it writes to the card: the compiled-solver cache the NMPC uses.
    assert svc["CacheDirectory"] == "convoy-relay"
    assert "CONVOY_RELAY_CACHE=/var/cache/convoy-relay" in unit_path.read_text()
    assert svc["ProtectSystem"] == "strict" and svc["DynamicUser"] == "yes"
    # The watchdog must allow a few 2 Hz ticks (a single slow solve is not a hang).
    watchdog_s = float(svc["WatchdogSec"].rstrip("s"))
    assert watchdog_s >= 4 * load_default_params().companion.tick_s
    etc = tmp_path / "etc/convoy-relay"
    assert (etc / "tables").is_dir()
    assert (etc / "params.toml").read_text() == Path(load_default_params().source).read_text()
    dropin = read_unit((tmp_path / "etc/systemd/journald.conf.d/convoy-relay.conf").read_text())
    assert dropin["Journal"]["SystemMaxUse"].endswith("M")
    assert "SystemKeepFree" in dropin["Journal"]


def test_every_variable_execstart_uses_is_in_the_env_file(tmp_path):
    assert install(tmp_path) == 0
    unit = read_unit((tmp_path / "etc/systemd/system/relay-companion.service").read_text())
    cmds = unit["Service"]["ExecStart"] + unit["Service"]["ExecStartPre"]
    used = set(re.findall(r"\$\{?([A-Z_]+)\}?", cmds))
    env = (tmp_path / "etc/convoy-relay/companion.env").read_text()
    defined = {ln.split("=", 1)[0] for ln in env.splitlines() if ln and not ln.startswith("#")}
    assert used and used <= defined
    assert {"RELAY_MAP_HASH", "RELAY_UAV_ID", "RELAY_PARAMS"} <= used
    assert "RELAY_AUTOPILOT" in defined  # preflight reads it


def test_existing_config_is_kept_unless_forced(tmp_path, capsys):
    assert install(tmp_path) == 0
    env = tmp_path / "etc/convoy-relay/companion.env"
    env.write_text("RELAY_MAVLINK=/dev/ttyAMA0,57600\n")
    unit = tmp_path / "etc/systemd/system/relay-companion.service"
    unit.write_text("stale")
    capsys.readouterr()
    assert install(tmp_path) == 0
    assert "keep (exists" in capsys.readouterr().out
    assert env.read_text() == "RELAY_MAVLINK=/dev/ttyAMA0,57600\n"
    assert "Type=notify" in unit.read_text()  # ours: always replaced
    assert install(tmp_path, "--force-config") == 0
    assert "RELAY_PARAMS=/etc/convoy-relay/params.toml" in env.read_text()
    assert not list(tmp_path.rglob(".*.tmp*"))  # no temp files left behind


def test_rejects_relative_bin_invalid_params_and_unprivileged_root(tmp_path, capsys, monkeypatch):
    assert main(["install-service", "--prefix", str(tmp_path), "--bin", "relay-companion"]) == 2
    assert "absolute path" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission]\nname = 'x'\n")
    assert install(tmp_path, "--params", str(bad)) == 2
    assert "invalid parameter file" in capsys.readouterr().err
    assert install(tmp_path, "--params", str(tmp_path / "none.toml")) == 2
    assert "cannot read parameter file" in capsys.readouterr().err
    monkeypatch.setattr("os.geteuid", lambda: 1000)
    assert main(["install-service", "--bin", BIN]) == 2
    assert "needs root" in capsys.readouterr().err


def test_unwritable_prefix_is_a_clear_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["install-service", "--prefix", str(blocker), "--bin", BIN]) == 1
    assert f"cannot write {blocker}/etc" in capsys.readouterr().err
    assert blocker.read_text() == ""


def test_default_executable_is_this_venvs_script():
    exe = deploy.default_executable()
    assert Path(exe).is_absolute() and Path(exe).name == "relay-companion"


def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed on this machine")
    assert install(tmp_path, "--bin", "/bin/true") == 0
    unit = tmp_path / "etc/systemd/system/relay-companion.service"
    text = unit.read_text().replace(
        "EnvironmentFile=/etc/convoy-relay/", f"EnvironmentFile={tmp_path}/etc/convoy-relay/"
    )
    unit.write_text(text)
    res = subprocess.run(
        ["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60
    )
    complaints = [ln for ln in (res.stdout + res.stderr).splitlines() if unit.name in ln]
    assert res.returncode == 0 and complaints == [], complaints


def test_execstart_parses_with_the_real_run_command(tmp_path):
    """The unit's command line, expanded with the env file as systemd does, is accepted by
    `relay-companion run`'s own argument parser (catches option names drifting apart)."""
    import argparse

    from companion.commands import run_cmd

    assert install(tmp_path) == 0
    unit = read_unit((tmp_path / "etc/systemd/system/relay-companion.service").read_text())
    env = read_env_file(tmp_path / "etc/convoy-relay/companion.env")
    env["RELAY_MAP_HASH"] = "a" * 64
    env["RELAY_RUN_ARGS"] = "--pair-id uav2 --clock telemetry"
    words = expand_exec(unit["Service"]["ExecStart"], env)
    assert words[:2] == [BIN, "run"]
    p = argparse.ArgumentParser()
    run_cmd.add_arguments(p)
    args = p.parse_args(words[2:])
    assert args.params == "/etc/convoy-relay/params.toml"
    assert args.table == "/etc/convoy-relay/tables/orbit.table"
    assert args.expected_map_hash == "a" * 64 and args.uav_id == "uav1"
    assert args.mavlink == "/dev/serial0,921600" and args.log == "-"
    assert args.zenoh_config == "/etc/convoy-relay/zenoh.json5"
    assert args.pair_id == "uav2" and args.clock == "telemetry"


def test_execstartpre_refuses_an_empty_map_hash(tmp_path):
    """Run the unit's ExecStartPre as systemd would ($$ -> $) with and without a map hash."""
    import os
    import shlex

    assert install(tmp_path) == 0
    unit = read_unit((tmp_path / "etc/systemd/system/relay-companion.service").read_text())
    argv = [w.replace("$$", "$") for w in shlex.split(unit["Service"]["ExecStartPre"])]
    assert argv[:2] == ["/bin/sh", "-c"]
    env = {k: v for k, v in os.environ.items() if k != "RELAY_MAP_HASH"}
    empty = subprocess.run(argv, env={**env, "RELAY_MAP_HASH": ""}, capture_output=True,
                           text=True, timeout=30)
    assert empty.returncode == 1 and "set RELAY_MAP_HASH in /etc/convoy-relay/companion.env" in empty.stderr
    ok = subprocess.run(argv, env={**env, "RELAY_MAP_HASH": "a" * 64}, capture_output=True,
                        timeout=30)
    assert ok.returncode == 0
