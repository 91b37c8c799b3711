"""Shared fixtures: where the real data lives, and small synthetic scenes made once per session."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PME_SFM_SHARED", REPO.parent / "shared"))


# ----------------------------------------------------------------------------- test tiers
# `./run tests -m "not slow"` is the quick tier: every test that runs COLMAP's mapper (itself or through a
# fixture it needs) must carry @pytest.mark.slow. The mapper always runs through child_process.call; the
# wrapper below counts those calls per test and fails a test that is not marked (the mapper still runs).
_mapper_runs: dict[str, int] = {}
_current_test: list = [None]


def pytest_configure(config):
    from pme_sfm import child_process
    from pme_sfm.reconstruction import mapping

    real_call = child_process.call

    def counting_call(fn, *args, **kwargs):
        if fn in (mapping.map_to_disk, mapping.map_to_disk_with_usage) and _current_test[0] is not None:
            _mapper_runs[_current_test[0]] = _mapper_runs.get(_current_test[0], 0) + 1
        return real_call(fn, *args, **kwargs)

    child_process.call = counting_call


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    _current_test[0] = item.nodeid


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if call.when != "teardown":
        return
    runs = _mapper_runs.pop(item.nodeid, 0)
    _current_test[0] = None
    if runs and item.get_closest_marker("slow") is None and report.passed:
        report.outcome = "failed"
        report.longrepr = (f"{item.nodeid} runs COLMAP's mapper ({runs}x, in the test or a fixture it needs): "
                           "mark it @pytest.mark.slow")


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
