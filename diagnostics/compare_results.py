"""Compare the ``results.json`` of two evaluations of one run, key by key, timings left out.

Used to show that a change of code leaves a run's results unchanged: train a run on the former
code, copy the run folder, evaluate the copy again on the new code (``torchrl-goalplan eval``),
then::

    python diagnostics/compare_results.py OLD_RUN NEW_RUN

prints, per method, ``identical`` or the keys that differ, and the columns the new rows add.
Timings (keys ending in ``seconds`` or ``_per_s``) are not compared. The exit status is 1 when a
row differs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _is_timing(key: str) -> bool:
    return key.endswith(("seconds", "_per_s"))


def compare(old_dir: Path, new_dir: Path, name: str = "results.json") -> bool:
    """Print the comparison of ``old_dir/name`` with ``new_dir/name``; True when identical."""
    old = json.loads((old_dir / name).read_text())
    new = json.loads((new_dir / name).read_text())
    if [r["method"] for r in old] != [r["method"] for r in new]:
        print(f"methods differ: {[r['method'] for r in old]} vs {[r['method'] for r in new]}")
        return False
    same = True
    for o, n in zip(old, new, strict=True):
        diff = {k: (o[k], n.get(k)) for k in o if not _is_timing(k) and o[k] != n.get(k)}
        added = sorted(set(n) - set(o))
        print(f"{o['method']}: {'identical' if not diff else diff}; new columns {added}")
        same &= not diff
    return same


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path, help="run folder evaluated by the former code")
    parser.add_argument("new", type=Path, help="its copy, evaluated again by the new code")
    parser.add_argument("--file", default="results.json", help="the results file to compare")
    args = parser.parse_args(argv)
    return 0 if compare(args.old, args.new, args.file) else 1


if __name__ == "__main__":
    sys.exit(main())
