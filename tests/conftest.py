"""Shared test fixtures: where the read-only shared data lives, and the corpus as parameters.

The shared folder sits beside the repository (``../shared``) and is never copied in; every test
that needs it skips cleanly when it is absent, so a fresh clone without it still passes.

Test functions that take one of these arguments are parametrized over the corpus manifest:

* ``corpus_entry``: every main file;
* ``positive_entry``: files that must cook (not negative, not Draco/meshopt-compressed);
* ``negative_entry``: files that must be rejected.

Each entry is the manifest's dict plus ``"file"``, the absolute path of the main file.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"
CORPUS_DIR = SHARED_DIR / "corpus"

# `from tests import gltf_reference` works whether pytest runs as `pytest` or `python -m pytest`.
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

_COMPRESSION = {"KHR_draco_mesh_compression", "EXT_meshopt_compression"}


def _manifest() -> list[dict[str, Any]]:
    path = CORPUS_DIR / "manifest.json"
    if not path.is_file():
        return []
    entries = json.loads(path.read_text(encoding="utf-8"))
    for e in entries:
        e["file"] = str(CORPUS_DIR / e["path"])
    return entries


def is_compressed(entry: dict[str, Any]) -> bool:
    return bool((set(entry["extensions_used"]) | set(entry["extensions_required"])) & _COMPRESSION)


_SELECTIONS = {
    "corpus_entry": lambda e: True,
    "positive_entry": lambda e: not e["negative"] and not is_compressed(e),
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
