"""Redraw a mapping report's two summary figures (per_world_f1.png, pr_scatter.png) from its report.json.

The figures need only the per-run records the report saved (method, world, node-level metrics),
so a change of how they are drawn reaches the committed reports without rebuilding their runs:

    python scripts/redraw_summary_figures.py reports/paper reports/paper-small ...

The numbers are the report's own; the README beside the figures is not touched.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.artifacts import read_json
from pipeline.report import figures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", type=Path, help="report folders holding report.json")
    args = ap.parse_args(argv)
    for folder in args.reports:
        records = read_json(folder / "report.json")["runs"]
        for draw, name in ((figures.per_world_bars, "per_world_f1.png"), (figures.pr_scatter, "pr_scatter.png")):
            png = draw(records, folder / name)
            print(f"{folder / name}: {'redrawn' if png else 'no node-level records, not drawn'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
