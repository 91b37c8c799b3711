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


# ----------------------------------------------------------------------------- --config and --set

def _parse(*argv):
    from pme_sfm.cli import build_parser

    return build_parser().parse_args(list(argv))


def test_set_and_config_reach_every_option_and_typed_flags_win(tmp_path):
    import json

    from pme_sfm.options import command_line_options
    from pme_sfm.reconstruction import reconstruct

    config = tmp_path / "reconstruct.json"
    config.write_text(json.dumps({"seed": 7, "mapper": "global", "min_inlier_ratio": 0.5}))
    args = _parse("reconstruct", "S", "-o", "O", "--config", str(config), "--set", "min_inlier_ratio=0.4",
                  "--set", "scene_feature_options.num_frames=3", "--joint-noise-px", "5")
    conf = command_line_options(args, reconstruct.options_from_flags)
    assert conf["seed"] == 7 and conf["mapper"] == "global"           # --config over the flags' defaults
    assert conf["min_inlier_ratio"] == 0.4                             # --set over --config
    assert conf["scene_feature_options"] == {"num_frames": 3}          # dotted: a nested option
    assert conf["joint_noise_px"] == 5.0                               # a typed flag over everything
    args = _parse("reconstruct", "S", "-o", "O", "--set", "mapper=incremental", "--mapper", "global")
    assert command_line_options(args, reconstruct.options_from_flags)["mapper"] == "global"


def test_run_takes_stage_options_from_set_without_copied_flags(tmp_path):
    import json

    from pme_sfm.errors import InputError
    from pme_sfm.pipeline import _run_config

    config = tmp_path / "run.json"
    config.write_text(json.dumps({"reconstruct": {"seed": 3, "mapper": "global"}, "overlays": False}))
    conf = _run_config(_parse("run", "S", "-o", "O", "--config", str(config),
                              "--set", "match.geometric.agree_threshold_px=20", "--set", "reconstruct.mapper=incremental",
                              "--set", "sync.estimate.max_offset_s=2", "--num-people", "4"))
    assert conf["match"] == {"geometric": {"agree_threshold_px": 20}, "num_people": 4}
    assert conf["reconstruct"] == {"seed": 3, "mapper": "incremental"} and conf["overlays"] is False
    assert conf["sync"] == {"estimate": {"max_offset_s": 2}}
    for bad, named in (("match.no_such_option=1", "no_such_option"), ("colour.red=1", "colour"),
                       ("reconstruct.mapper=fast", "mapper"), ("match=3", "match"),
                       ("match.geometric.agree_threshold_px=-1", "agree_threshold_px")):
        with pytest.raises(InputError, match=named) as e:
            _run_config(_parse("run", "S", "-o", "O", "--set", bad))
        assert str(e.value).startswith("--set")


def test_set_item_syntax_errors_name_the_item():
    from pme_sfm.errors import InputError
    from pme_sfm.options import parse_set_items

    assert parse_set_items(["a.b=1", "a.c=[1, 2]", "d=text"]) == {"a": {"b": 1, "c": [1, 2]}, "d": "text"}
    for bad in (["novalue"], ["a..b=1"], ["=1"], ["a=1", "a.b=2"]):
        with pytest.raises(InputError, match="--set"):
            parse_set_items(bad)


def test_a_stage_run_with_set_does_what_it_says(synth_scene, tmp_path):
    """`match --set num_people=2` on a three-person scene gives two people, as `--num-people 2` would."""
    import json

    scene = synth_scene("easy", num_frames=12)
    assert main(["-q", "match", str(scene), "-o", str(tmp_path / "m"), "--set", "num_people=2",
                 "--set", "cues=geometry"]) == 0
    matching = json.loads((tmp_path / "m" / "matching.json").read_text())
    assert matching["counts"]["identities"] == 2 and matching["cues"] == ["geometry"]
