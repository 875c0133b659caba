"""Where the repository and the read-only shared data live, named once.

The shared folder sits beside the repository (``../shared``) and is never copied in; whatever
reads it checks for it and skips (tests) or leaves the case out (benchmarks) when it is absent.
"""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED_DIR = REPO_ROOT.parent / "shared"
CORPUS_DIR = SHARED_DIR / "corpus"
TANGENT_ORACLE_DIR = SHARED_DIR / "oracle" / "tangents"
