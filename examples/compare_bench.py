"""Compare two `cvd bench` runs row by row (run-to-run noise, or before/after a change).

    python examples/compare_bench.py runs/bench_quick_a runs/bench_quick_b

Prints, per clip and method, AbsRel, consistency and end-to-end time of both runs side by side,
then the median and largest absolute AbsRel difference over the rows both runs finished.
"""

import argparse
import json
import sys
from pathlib import Path


def _rows(folder: Path) -> tuple[dict, float | None]:
    path = folder / "results.json"
    if not path.is_file():
        print(f"compare_bench: error: {path} does not exist\nhint: give folders written by cvd bench --out", file=sys.stderr)
        sys.exit(2)
    results = json.loads(path.read_text())
    return {(r["clip"], r["method"]): r for r in results["rows"]}, results.get("seconds")


def _cell(row: dict | None, key: str) -> str:
    if row is None:
        return "-"
    if row.get("exit"):
        return f"exit {row['exit']}"
    value = row.get(key)
    return "" if value is None else f"{value:.4g}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", type=Path, help="first bench folder (holds results.json)")
    parser.add_argument("b", type=Path, help="second bench folder")
    args = parser.parse_args()
    (a, sec_a), (b, sec_b) = _rows(args.a), _rows(args.b)
    print("| clip | method | AbsRel a | AbsRel b | consistency a | consistency b | end to end a (s) | end to end b (s) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    diffs = []
    for key in list(a) + [k for k in b if k not in a]:
        ra, rb = a.get(key), b.get(key)
        print(f"| {key[0]} | {key[1]} | {_cell(ra, 'abs_rel')} | {_cell(rb, 'abs_rel')} | {_cell(ra, 'consistency')} | "
              f"{_cell(rb, 'consistency')} | {_cell(ra, 'end_to_end_s')} | {_cell(rb, 'end_to_end_s')} |")
        if ra and rb and not ra.get("exit") and not rb.get("exit"):
            diffs.append(abs(ra["abs_rel"] - rb["abs_rel"]))
    diffs.sort()
    if diffs:
        print(f"\n{len(diffs)} rows in both: AbsRel difference median {diffs[len(diffs) // 2]:.4f}, largest {diffs[-1]:.4f}; "
              f"suite time {sec_a:.0f} s and {sec_b:.0f} s")


if __name__ == "__main__":
    main()
