"""The fuzzer's contract as a test: 10^4 mutated inputs, every one a success or a coded error.

`make fuzz` runs 10^5 cases through the same harness (tests/support/fuzz.py). The case set is
fixed (seed 1) so a failure here reproduces with `python -m tests.support.fuzz --replay ID`.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support import fuzz

CASES = 10_000


@pytest.fixture(scope="module")
def corpus(corpus_dir: Path) -> Path:
    if not all((corpus_dir / rel).is_file() for rel in fuzz.SEEDS):
        pytest.skip("fuzz seed files missing from the corpus")
    return corpus_dir


@pytest.mark.slow
def test_ten_thousand_mutations_end_in_success_or_coded_error(corpus: Path) -> None:
    result = fuzz.fuzz(CASES, seed=1, workers=2, corpus=corpus, time_limit=10.0)
    print(result.report())
    assert result.cases == CASES and sum(result.outcomes.values()) == CASES
    assert result.bad == 0, result.report()
    # Bounded time per case: far below the 10 s alarm (the slowest seen is ~0.5 s).
    assert result.max_seconds < 5.0, result.report()
    # The mutations reach deep: successes, container, schema, bounds, index, graph and
    # cooked-file errors all occur (a fuzzer stuck in the JSON parser would fail this).
    codes = {k.split(":", 1)[1] for k in result.outcomes if ":" in k}
    for needed in ("ok", "E_JSON", "E_GLB", "E_SCHEMA", "E_REFERENCE", "E_BUFFER_BOUNDS",
                   "E_INDEX_RANGE", "E_NODE_GRAPH", "E_NON_FINITE", "SceneFormatError"):
        assert needed in codes, (needed, result.report())
    assert result.outcomes["open:ok"] > 0  # CRC-fixed rewrites that stay valid also occur


def test_harness_reports_an_uncaught_exception_as_a_crash(corpus: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    """The harness must be able to fail: a cooker that raises anything but CookError."""
    import cooker.cook

    ws = fuzz.make_workspace(corpus, tmp_path)

    def broken(*args: object, **kwargs: object) -> None:
        raise KeyError("boom")

    monkeypatch.setattr(cooker.cook, "cook", broken)
    case = next(i for i in range(1000) if fuzz.make_case(ws, 1, i)["target"] == "cook")
    outcome, _, detail = fuzz.run_case(ws, 1, case)
    assert outcome == "CRASH cook:KeyError" and "boom" in detail


def test_cases_are_reproducible(corpus: Path, tmp_path: Path) -> None:
    ws = fuzz.make_workspace(corpus, tmp_path)
    for i in range(50):
        a, b = fuzz.make_case(ws, 7, i), fuzz.make_case(ws, 7, i)
        assert a == b


def test_crc_fixup_makes_a_rewritten_scene_pass_the_checksums(corpus: Path,
                                                             tmp_path: Path) -> None:
    """Rewrites must get past the CRCs to reach the range checks behind them."""
    import runtime

    ws = fuzz.make_workspace(corpus, tmp_path)
    data = bytearray(ws.scenes["Box/Box.gltf"])
    data[-1] ^= 0x20  # inside the metadata JSON: a different but valid character
    path = tmp_path / "x.hscene"
    path.write_bytes(bytes(data))
    with pytest.raises(runtime.SceneFormatError, match="checksum"):
        runtime.open(path)
    path.write_bytes(fuzz.fix_scene_crcs(bytes(data)))
    with pytest.raises(runtime.SceneFormatError) as exc:
        runtime.open(path)
    assert "checksum" not in str(exc.value)


JSON_VALUE_CASES = 400


def test_json_value_mutations_end_in_success_or_coded_error_in_bounded_memory(
        corpus: Path) -> None:
    """Every value of the seeds replaced by a huge integer, a lone surrogate, a control
    character, the wrong type or a huge array: a short fixed batch of `make fuzz`'s
    `json-values` family. No crash, no timeout, reports that print, workers under 1 GiB."""
    result = fuzz.fuzz(JSON_VALUE_CASES, seed=1, workers=2, corpus=corpus, time_limit=10.0,
                       family="json-values")
    print(result.report())
    assert result.cases == JSON_VALUE_CASES and result.bad == 0, result.report()
    # time per case is bounded by the 10 s alarm (a TIMEOUT is `bad`): the slowest cases, 60000
    # nodes with 20000 accessors through validate and three reports, take ~2 s on an idle core
    assert 0 < result.peak_rss_bytes < 1 << 30, result.report()
    codes = {k.split(":", 1)[1] for k in result.outcomes if ":" in k}
    assert {"ok", "E_SCHEMA", "E_JSON"} <= codes, result.report()
    assert result.outcomes["report:ok"] > 0


def test_json_value_cases_write_integers_json_cannot(corpus: Path, tmp_path: Path) -> None:
    """The 5000-digit integers reach the file as digits (json.dumps refuses to write them)."""
    obj = {"a": fuzz.JSON_VALUES[2], "b": ["-" + fuzz.JSON_VALUES[1]], "c": "\ud800"}
    text = fuzz.dumps_json_values(obj)
    assert b'"a": ' + b"7" * 5000 + b"," in text and b"-" + b"7" * 400 + b"]" in text
    assert b'"\\ud800"' in text
