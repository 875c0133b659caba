"""The structure-aware `.hscene` fuzzer's contract as a test: a short fixed batch.

`make fuzz` runs a long batch through the same harness (tests/support/scene_fuzz.py); the case
set is fixed (seed 1) so a failure here reproduces with
`python -m tests.support.scene_fuzz --replay ID`.
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from tests.support import scene_fuzz
from tests.support.scenes import Verdicts

CASES = 200


def test_mutated_scenes_are_refused_with_a_known_code_or_accepted_by_every_reader() -> None:
    result = scene_fuzz.fuzz(CASES, seed=1, cli_cases=8, inspect_sample=1)
    print(result.report())
    assert result.cases == CASES and sum(result.outcomes.values()) == CASES
    assert result.bad == 0, result.report()
    # The mutations get past the CRCs to every kind of check (a fuzzer stuck at a checksum
    # would fail this), and some mutated files stay valid.
    for needed in ("accept", "E_HSCENE_STRUCTURE", "E_HSCENE_RANGE", "E_HSCENE_METADATA",
                   "E_HSCENE_FLAGS"):
        assert result.outcomes[needed] > 0, (needed, result.report())
    assert result.outcomes["E_HSCENE_CHECKSUM"] == 0


def test_cases_are_reproducible(tmp_path: Path) -> None:
    ws = scene_fuzz.make_workspace(tmp_path)
    for i in range(40):
        assert scene_fuzz.make_case(ws, 7, i) == scene_fuzz.make_case(ws, 7, i)


def test_the_harness_reports_an_uncaught_exception_and_a_disagreement(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The harness must be able to fail: a reader that raises, and readers that disagree."""
    ws = scene_fuzz.make_workspace(tmp_path)

    def crashing(path: Path) -> Verdicts:
        raise KeyError("boom")

    monkeypatch.setattr(scene_fuzz, "verdicts", crashing)
    outcome, detail, _ = scene_fuzz.run_case(ws, 1, 0)
    assert outcome == "CRASH KeyError" and "boom" in detail

    monkeypatch.setattr(scene_fuzz, "verdicts", lambda path: Verdicts(
        "E_HSCENE_RANGE", frozenset(), 1, "E_HSCENE_RANGE"))
    outcome, detail, _ = scene_fuzz.run_case(ws, 1, 0)
    assert outcome == "DISAGREE" and "validate found []" in detail


def test_the_cli_check_reports_an_exit_code_that_disagrees(tmp_path: Path) -> None:
    ws = scene_fuzz.make_workspace(tmp_path)
    path = tmp_path / "ok.hscene"
    path.write_bytes(scene_fuzz.scene_bytes(ws.seeds["synthetic"][0]))
    wrong = {path: "E_HSCENE_RANGE"}  # the file is valid: validate and inspect both exit 0
    problems = scene_fuzz.check_cli(wrong, 1, random.Random(0))
    assert any("validate exited 0" in p for p in problems)
    assert any(p.startswith(f"inspect {path}: exit 0") for p in problems)
