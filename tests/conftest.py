"""Shared fixtures: where the real data lives, and small synthetic scenes made once per session."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PME_SFM_SHARED", REPO.parent / "shared"))


def shared_path(*parts: str) -> Path:
    """A path under ../shared; skips the test with a clear reason when it is absent."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} is missing (set PME_SFM_SHARED)")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return shared_path()


@pytest.fixture(scope="session")
def synth_scene(tmp_path_factory):
    """Factory: ``synth_scene(preset, **overrides) -> scene folder``, cached per argument set."""
    from pme_sfm.synth.synthesize import main as synthesize

    cache: dict = {}

    def make(preset: str = "default", **overrides) -> Path:
        key = (preset, tuple(sorted(overrides.items())))
        if key not in cache:
            out = tmp_path_factory.mktemp(f"scene-{preset}") / "scene"
            cache[key] = synthesize(out, preset=preset, overrides=overrides)
        return cache[key]

    return make
