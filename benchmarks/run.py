"""`make bench`: run every benchmarks/bench_*.py and collect their results under build/bench/.

Benchmarks measure and chart; they assert nothing (tests do that). Each module exposes
`run(out_dir: Path, quick: bool) -> dict`, writes its own JSON and PNG charts into `out_dir`
(`NAME.json` with `NAME.png` or `NAME_*.png`, which is how the report finds them), and returns a
summary that lands in `build/bench/summary.json`. Then `environment.json` (the machine, the
peers' versions) and `index.html`, one page of every chart and table (`benchmarks.report`).
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import time
import traceback
from pathlib import Path

import benchmarks
from benchmarks import report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("build/bench"))
    parser.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    parser.add_argument("--only", nargs="*", default=None, help="bench names, e.g. culling")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    names = sorted(m.name for m in pkgutil.iter_modules(benchmarks.__path__)
                   if m.name.startswith("bench_"))
    if args.only:
        names = [n for n in names if n.removeprefix("bench_") in args.only]
    env = report.environment()
    (args.out / "environment.json").write_text(json.dumps(env, indent=2, sort_keys=True))
    summary: dict[str, object] = {"machine": env["machine"], "quick": args.quick, "benches": {}}
    failed = []
    for name in names:
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        try:
            result = importlib.import_module(f"benchmarks.{name}").run(args.out, args.quick)
        except Exception:  # one broken bench must not hide the others' numbers
            traceback.print_exc()
            failed.append(name)
            result = {"error": traceback.format_exc(limit=3)}
        summary["benches"][name] = {"seconds": round(time.perf_counter() - t0, 2),  # type: ignore[index]
                                    "result": result}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True,
                                                      default=str))
    print(f"wrote {args.out / 'summary.json'}, {report.write_report(args.out, env)}"
          + (f"; failed: {failed}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
