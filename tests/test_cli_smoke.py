from __future__ import annotations

import json

from companion.cli import main as companion_main


def test_companion_params_command(capsys, root):
    assert companion_main(["params", "--params", str(root / "params" / "default.toml")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["uav"]["v0_m_s"] == 20.0


def test_companion_params_bad_file(capsys, tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("[uav]\n")
    assert companion_main(["params", "--params", str(f)]) == 2
    assert "missing section" in capsys.readouterr().err


def test_no_command_prints_help(capsys):
    assert companion_main([]) == 2
