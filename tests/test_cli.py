"""Every subcommand's --help works, and bad input ends with a clear message, not a traceback."""
from __future__ import annotations

import subprocess
import sys

import pytest

from pme_sfm.cli import COMMANDS, main


def test_top_level_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_subcommand_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: pme-sfm " + command in capsys.readouterr().out


def test_bad_scene_gives_a_message_not_a_traceback(tmp_path):
    scene = tmp_path / "scene"
    scene.mkdir()
    proc = subprocess.run([sys.executable, "-m", "pme_sfm", "run", str(scene), "-o", str(tmp_path / "out")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "cameras.json" in proc.stderr and str(scene) in proc.stderr
