"""Each sector's rolling training score of a case-D run (the trainer's score_rolling_A/_B/_C scalars), one
figure, so that one sees which sector holds a mixed run back from the convergence rule.

    python scripts/sector_curves.py experiments/diagnostics/transfer_fromC_s0 docs/transfer_sectors.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from atc_torchrl.experiments.report import lines_png


def scalar(run: Path, name: str) -> dict[int, float]:
    """step -> value of one csv scalar of a run folder (csv/<experiment>/scalars/<name>.csv)."""
    files = sorted(run.glob(f"csv/*/scalars/{name}.csv"))
    if not files:
        raise SystemExit(f"{run}: no csv/*/scalars/{name}.csv; give the folder of a case-D training run "
                         "(train.py with logger.csv=true)")
    with open(files[0], newline="") as f:
        return {int(r[0]): float(r[1]) for r in csv.reader(f) if r}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="case-D run folders")
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    args = ap.parse_args()
    panels = []
    for run in args.runs:
        episodes = scalar(run, "episodes")
        series = {}
        for name, label in [("score_rolling", "all"), ("score_rolling_A", "A"), ("score_rolling_B", "B"),
                            ("score_rolling_C", "C")]:
            values = scalar(run, name)
            steps = [s for s in sorted(values) if s in episodes and values[s] == values[s]]  # nan: none yet
            series[label] = ([episodes[s] for s in steps], [values[s] for s in steps])
        panels.append({"series": series, "xlabel": f"training episode ({run.name})",
                       "ylabel": "rolling score (each sector: its last 150)", "ylim": (20, 30.2)})
    print(lines_png(args.out, panels, "case D: each sector's rolling training score", columns=3))


if __name__ == "__main__":
    main()
