"""Shared fixtures: one tiny-profile store (stage cache + MLflow sqlite) for the end-to-end
tests, so world, demonstrations and the IL checkpoint are computed once per session.

The suite runs in 2 pytest-xdist workers (pyproject's addopts). A session fixture is made once
per worker, so every test on the tiny store goes to one worker, in file order (`--dist
loadgroup`); the other worker takes the rest of the suite meanwhile."""
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("tiny_store")


def store_overrides(store: Path) -> list[str]:
    return ["profile=tiny", f"cache_dir={store}/cache", f"tracking.uri=sqlite:///{store}/mlflow.db"]


def pytest_collection_modifyitems(items):
    for item in items:
        if "tiny_store" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("tiny_store"))
