#!/usr/bin/env python
"""Hostile inputs and faults, as a new user would bring them, each run through the `pme-sfm` command
line; prints a markdown table: case, exit code, the one error line (trimmed), and whether anything
outside OUT changed (inputs modified, files written elsewhere).

    .venv/bin/python tools/hostile_inputs.py            # every case (about a minute)
    .venv/bin/python tools/hostile_inputs.py --keep DIR  # keep the scratch folders in DIR

Reproduces the cases of issue 11 on a 3-camera synthetic scene (`pme-sfm synth --cameras 3
--people 2 --frames 20 --seed 1`); the tests (tests/test_faults.py, tests/test_hostile_input.py)
assert the same behaviour.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PME_SFM = [sys.executable, "-m", "pme_sfm", "-q"]


def snapshot(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


def edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def first_pose(scene: Path) -> Path:
    return sorted((scene / "poses" / "cam0").glob("*.json"))[0]


def set_param(index, value):
    return lambda s: edit_json(s / "cameras.json", lambda d: d["cameras"]["cam0"]["params"].__setitem__(index, value))


def set_key(key, value):
    return lambda s: edit_json(s / "cameras.json", lambda d: d["cameras"]["cam0"].__setitem__(key, value))


def add_camera(name, **changes):
    return lambda s: edit_json(s / "cameras.json", lambda d: d["cameras"].__setitem__(
        name, {**d["cameras"]["cam0"], **changes}))


def set_joint(value, index=0):
    return lambda s: edit_json(first_pose(s), lambda d: d["people"][0]["pose_keypoints_2d"].__setitem__(index, value))


def all_joints_at_one_pixel(scene: Path) -> None:
    for path in (scene / "poses").rglob("*.json"):
        edit_json(path, lambda d: [p.__setitem__("pose_keypoints_2d", [500.0 if i % 3 < 2 else v for i, v in
                                                                     enumerate(p["pose_keypoints_2d"])])
                                   for p in d["people"]])


def features_in_some_files(scene: Path) -> None:
    edit_json(first_pose(scene), lambda d: [p.pop("feature") for p in d["people"]])


def many_people(n):
    return lambda s: edit_json(first_pose(s), lambda d: d.__setitem__("people", (d["people"] * n)[:n]))


def duplicate_camera_key(scene: Path) -> None:
    text = (scene / "cameras.json").read_text()
    entry = json.dumps(json.loads(text)["cameras"]["cam0"])
    (scene / "cameras.json").write_text(text.replace('"cam0":', f'"cam0": {entry}, "cam0":', 1))


def raw_text(name, text):
    return lambda s: (s / name).write_text(text)


def deep_nesting(scene: Path) -> None:
    first_pose(scene).write_text("[" * 100_000 + "]" * 100_000)


def huge_frame_number(scene: Path) -> None:
    shutil.copy(first_pose(scene), scene / "poses" / "cam0" / f"{2**64}.json")


def wrong_identities(scene: Path) -> None:
    rows = [json.loads(line) for line in (scene / "ids.jsonl").read_text().splitlines()]
    rows[0]["ids"].append(0)
    (scene / "ids.jsonl").write_text("\n".join(map(json.dumps, rows)))


# name -> (how the scene is spoiled, the command: {scene}, {out}, {run} = a finished run, {tmp})
CASES = {
    "camera named ../../../PWNED": (add_camera("../../../PWNED"), "run {scene} -o {out}"),
    "camera named a/b": (add_camera("a/b"), "run {scene} -o {out}"),
    "camera name with a NUL byte": (add_camera("nul\u0000x"), "run {scene} -o {out}"),
    "merge R R -o R": (None, "merge {run} {run} -o {run} --overwrite"),
    "merge onto a folder pme_sfm did not write": (None, "merge {run} {run} -o {tmp}/mine --overwrite"),
    "-o SCENE/poses/cam0": (None, "run {scene} -o {scene}/poses/cam0"),
    "-o SCENE": (None, "match {scene} -o {scene}"),
    "every joint at (500, 500)": (all_joints_at_one_pixel, "run {scene} -o {out}"),
    "a coordinate of 1e300": (set_joint(1e300), "run {scene} -o {out}"),
    "focal length 0": (set_param(0, 0), "run {scene} -o {out}"),
    "focal length 1e308": (set_param(0, 1e308), "run {scene} -o {out}"),
    "focal length negative": (set_param(0, -800.0), "run {scene} -o {out}"),
    "true as a camera parameter": (set_param(0, True), "run {scene} -o {out}"),
    "parameter 10^400": (set_param(1, 10**400), "run {scene} -o {out}"),
    "width 1e400": (raw_text("cameras.json.tmp", ""), "run {scene} -o {out}"),
    'width "1920"': (set_key("width", "1920"), "run {scene} -o {out}"),
    "width 1920.9": (set_key("width", 1920.9), "run {scene} -o {out}"),
    "frame number above 2^63": (huge_frame_number, "run {scene} -o {out}"),
    "100,000-deep nested JSON array": (deep_nesting, "run {scene} -o {out}"),
    "features in only some pose files": (features_in_some_files, "run {scene} -o {out}"),
    "--stature-m inf": (None, "run {scene} -o {out} --stature-m inf"),
    "--stature-m -1.7": (None, "run {scene} -o {out} --stature-m -1.7"),
    '"joint_noise_px": "three" in --config': (raw_text("run.json", '{"reconstruct": {"joint_noise_px": "three"}}'),
                                               "run {scene} -o {out} --config {scene}/run.json"),
    "camera of 10^6 px with no poses": (add_camera("huge", width=10**6, height=10**6), "run {scene} -o {out}"),
    "camera of 60000 x 60000 px with no poses": (add_camera("big", width=60000, height=60000),
                                                  "overlays {scene} -o {out}"),
    "duplicate camera keys": (duplicate_camera_key, "run {scene} -o {out}"),
    "identities with more ids than people": (wrong_identities,
                                             "reconstruct {scene} --identities {scene}/ids.jsonl -o {out}"),
    "2,000 people in one pose file": (many_people(2000), "match {scene} -o {out}"),
    "300 people in one pose file": (many_people(300), "match {scene} -o {out}"),
    "--fps nan": (None, "run {scene} -o {out} --fps nan"),
}


def width_1e400(scene: Path) -> None:
    text = (scene / "cameras.json").read_text()
    (scene / "cameras.json").write_text(text.replace('"width": ', '"width": 1e400, "w": ', 1))


CASES["width 1e400"] = (width_1e400, CASES["width 1e400"][1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keep", type=Path, default=None, help="keep the scratch folders here")
    args = parser.parse_args()
    work = Path(args.keep or tempfile.mkdtemp(prefix="pme-hostile-"))
    base = work / "base"
    if not base.exists():
        subprocess.run([*PME_SFM, "synth", str(base), "--cameras", "3", "--people", "2", "--frames", "20",
                        "--seed", "1"], check=True)
        shutil.rmtree(base / "gt")
        subprocess.run([*PME_SFM, "match", str(base), "-o", str(work / "ids")], check=True, capture_output=True)
    run = work / "run"
    if not run.exists():
        subprocess.run([*PME_SFM, "run", str(base), "-o", str(run)], check=True, capture_output=True)
    print("| case | exit code | message | outside OUT unchanged |\n|---|---|---|---|")
    for name, (spoil, command) in CASES.items():
        case = work / f"case-{len(list(work.glob('case-*')))}"
        scene, out, tmp = case / "scene", case / "out", case / "tmp"
        shutil.copytree(base, scene)
        shutil.copy(work / "ids" / "identities.jsonl", scene / "ids.jsonl")
        (tmp / "mine").mkdir(parents=True)
        (tmp / "mine" / "thesis.tex").write_text("years of work")
        if spoil is not None:
            spoil(scene)
        before = {**snapshot(case), **{f"run/{k}": v for k, v in snapshot(run).items()}}
        argv = command.format(scene=scene, out=out, run=run, tmp=tmp).split()
        proc = subprocess.run([*PME_SFM, *argv], capture_output=True, text=True, timeout=600)
        after = {**snapshot(case), **{f"run/{k}": v for k, v in snapshot(run).items()}}
        changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k)
                         and not k.startswith("out"))
        errors = [line for line in proc.stderr.splitlines() if " E pme_sfm" in line or "Traceback" in line]
        message = errors[0].split("pme_sfm: ", 1)[-1] if errors else (proc.stderr.strip().splitlines() or ["-"])[-1]
        message = message.replace(str(case), "…").replace(str(work), "…").replace("|", "/")
        print(f"| {name} | {proc.returncode} | {message[:150]} | {'yes' if not changed else 'NO: ' + ', '.join(changed[:3])} |")
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
