"""Load scenes whose files are rewritten in place after `runtime.open`, in a child process.

Why a child: before the load checked what it copies, such a rewrite handed an out-of-range
index to the BLAS build, which crashes the process. A test that did that in pytest's own
process would take the whole run down with it; in a child, a crash is a failed case that names
itself (the child writes each case's name to a progress file before it starts it).

Run as ``python -m tests.support.rewrite CASES.json PROGRESS``. CASES.json is a list of
`RewriteCase` dicts; the child prints one JSON object: each case's outcome ("loaded", an
``E_*`` code, or "error: <type>: <message>") and the validation layer's messages.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any


@dataclass
class RewriteCase:
    name: str
    path: str
    """The scene file, opened first and then rewritten in place."""
    new_bytes: str | None
    """A file whose bytes overwrite the scene's (same inode, truncated to their length)."""
    truncate_to: int | None = None
    """Instead: cut the scene file to this many bytes."""
    verify_checksums: bool = True
    when: str = "before_load"
    """"before_load", or "after_tables": between the load's table check and its vertex and
    index copies (what a writer racing the load does)."""
    upload: str = "auto"
    """`Device.load`'s upload mode: "dma" copies through pinned slots even on lavapipe."""


def write_cases(path: Path, cases: list[RewriteCase]) -> None:
    path.write_text(json.dumps([asdict(c) for c in cases]))


def _rewrite(case: RewriteCase) -> None:
    st = os.stat(case.path)
    with open(case.path, "r+b") as f:  # noqa: PTH123 - a non-renaming writer on purpose
        if case.truncate_to is not None:
            f.truncate(case.truncate_to)
        else:
            data = Path(case.new_bytes).read_bytes()  # type: ignore[arg-type]
            f.write(data)
            f.truncate(len(data))
    # A writer a clock tick later: the file system's timestamps move (a rewrite within the same
    # tick as the open leaves them, and only content checks can tell).
    os.utime(case.path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))


def _load(device: Any, case: RewriteCase) -> str:
    import runtime
    from runtime import accel

    scene = runtime.open(case.path, verify_checksums=case.verify_checksums)
    original = accel.start_inputs
    if case.when == "after_tables":
        def racing(*args: Any, **kwargs: Any) -> Any:
            _rewrite(case)
            return original(*args, **kwargs)
        accel.start_inputs = racing  # type: ignore[assignment]
    else:
        _rewrite(case)
    try:
        gpu = device.load(scene, upload=case.upload)
        gpu.close()
        return "loaded"
    except runtime.SceneFormatError as exc:
        return exc.code.value
    except Exception as exc:  # noqa: BLE001 - the outcome, reported, is what the test judges
        return f"error: {type(exc).__name__}: {exc}"
    finally:
        accel.start_inputs = original  # type: ignore[assignment]
        scene.close()


def main(argv: list[str]) -> int:
    from runtime.device import Device

    cases = [RewriteCase(**c) for c in json.loads(Path(argv[0]).read_text())]
    progress = Path(argv[1])
    out: dict[str, Any] = {"results": {}, "messages": []}
    with Device(prefer="lavapipe") as device:
        for case in cases:
            progress.write_text(case.name)
            out["results"][case.name] = _load(device, case)
        out["messages"] = list(device.messages)
    progress.write_text("")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
