"""The package as pip installs it: every subpackage listed, the backends importable as pme_sfm.plugins."""
from __future__ import annotations

import configparser
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _listed_packages() -> set[str]:
    cfg = configparser.ConfigParser()
    cfg.read(REPO / "setup.cfg")
    return {line.strip() for line in cfg["options"]["packages"].splitlines() if line.strip()}


def test_every_package_folder_is_listed_in_setup_cfg():
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "pme_sfm").rglob("__init__.py")}
    found.add("pme_sfm.plugins")  # the plugins/ folder, installed under pme_sfm
    assert _listed_packages() == found


@pytest.mark.slow
def test_the_built_wheel_holds_the_backends_under_pme_sfm(tmp_path):
    import shutil

    source = tmp_path / "source"  # a copy: building in the checkout would leave build/ behind
    for name in ("pme_sfm", "plugins", "scenes"):
        shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("setup.cfg", "pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, source / name)
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(source)],
                          capture_output=True, text=True, timeout=600)
    if proc.returncode != 0 and "Could not find a version" in proc.stderr:
        pytest.skip("no package index for the build requirements")
    assert proc.returncode == 0, proc.stderr[-2000:]
    wheel = next(tmp_path.glob("pme_sfm-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "pme_sfm/plugins/yolox.py" in names and "pme_sfm/plugins/__init__.py" in names
    assert "pme_sfm/scene/cameras.py" in names and "pme_sfm/detect/detect_people.py" in names
    assert not any(name.startswith("plugins/") for name in names)  # no top-level `plugins` to clash with
