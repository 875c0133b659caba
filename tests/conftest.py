"""Shared test fixtures: the read-only shared data (located by `tests.support.paths`), and the
corpus as parameters.

The shared folder sits beside the repository (``../shared``) and is never copied in; every test
that needs it skips cleanly when it is absent, so a fresh clone without it still passes.

Test functions that take one of these arguments are parametrized over the corpus manifest:

* ``corpus_entry``: every main file;
* ``positive_entry``: files that must cook and that the independent reader
  (`tests.support.gltf_reference`) decodes: not negative, not Draco/meshopt-compressed;
* ``compressed_entry``: the Draco/meshopt-compressed files, which must cook too
  (`tests/test_compressed.py` compares them with their uncompressed twins);
* ``negative_entry``: files that must be rejected.

Each entry is the manifest's dict plus ``"file"``, the absolute path of the main file.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import pytest

from tests.support.compressed import uses_compression
from tests.support.paths import CORPUS_DIR, SHARED_DIR

_CACHE_ROOT: list[str] = []


def pytest_configure(config: pytest.Config) -> None:
    _CACHE_ROOT.append(tempfile.mkdtemp(prefix="himalaya-test-cache-"))


def pytest_unconfigure(config: pytest.Config) -> None:
    for root in _CACHE_ROOT:
        shutil.rmtree(root, ignore_errors=True)


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Each test gets its own empty $XDG_CACHE_HOME: `cook` and `build` read and write the cook
    cache there by default, so no test depends on (or fills) the user's cache, and no test sees
    another's entries (a cached hit would skip the cook a test means to run). A hook rather than
    an autouse fixture: Hypothesis refuses function-scoped fixtures on its tests."""
    os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="xdg-", dir=_CACHE_ROOT[0])


def _manifest() -> list[dict[str, Any]]:
    path = CORPUS_DIR / "manifest.json"
    if not path.is_file():
        return []
    entries = json.loads(path.read_text(encoding="utf-8"))
    for e in entries:
        e["file"] = str(CORPUS_DIR / e["path"])
    return entries


_SELECTIONS = {
    "corpus_entry": lambda e: True,
    "positive_entry": lambda e: not e["negative"] and not uses_compression(e),
    "compressed_entry": lambda e: not e["negative"] and uses_compression(e),
    "negative_entry": lambda e: e["negative"],
}


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    for name, keep in _SELECTIONS.items():
        if name not in metafunc.fixturenames:
            continue
        entries = [e for e in _manifest() if keep(e)]
        if entries:
            metafunc.parametrize(name, entries, ids=[e["path"] for e in entries], scope="module")
        else:
            metafunc.parametrize(name, [pytest.param(None, marks=pytest.mark.skip(
                reason=f"no corpus at {CORPUS_DIR}"))], ids=["no-corpus"], scope="module")


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED_DIR.is_dir():
        pytest.skip(f"shared data folder {SHARED_DIR} is absent")
    return SHARED_DIR


@pytest.fixture(scope="session")
def corpus_dir(shared_dir: Path) -> Path:
    if not (shared_dir / "corpus" / "manifest.json").is_file():
        pytest.skip(f"no corpus manifest under {shared_dir / 'corpus'}")
    return shared_dir / "corpus"


@pytest.fixture(scope="session")
def corpus_manifest(corpus_dir: Path) -> list[dict[str, Any]]:
    return _manifest()
