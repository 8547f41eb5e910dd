"""A candidate's screen in minutes, beside the rules (issue 28's iterations; the benchmark takes ~20 min a
policy): the benchmark's 20 held-out sectors pooled (a sector drawn per episode) at 1x, 2x and 3x, and case D
(A, B, C) at 1x, the same fresh episodes for every policy; one line per cell and mode: score of 30, safe %,
manoeuvres, speed changes and delay per aircraft.

    python scripts/screen_policy.py policies/d2mav_a_generalist_kick_s0.pt rules     # checkpoints or scripted
    python scripts/screen_policy.py runs/.../checkpoints/imitation.pt --episodes 40 --out /tmp/screen

Each cell is one `python -m atc_torchrl evaluate` (its result.json under --out/<name>/<cell>/).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CELLS = {"held-out 1x": ("generated:100000-100019", 1), "held-out 2x": ("generated:100000-100019", 2),
         "held-out 3x": ("generated:100000-100019", 3), "A, B, C 1x": ("D", 1)}


def screen(source: str, episodes: int, out: Path, aircraft: int = 30, cells=CELLS) -> dict:
    """{cell: {mode: summary}} of one policy (a .pt checkpoint, or a scripted policy's name)."""
    name = Path(source).stem if source.endswith(".pt") else source
    arg = [f"checkpoint={source}", "mode=both"] if source.endswith(".pt") else [f"policy={source}"]
    found = {}
    for cell, (case, traffic) in cells.items():
        folder = out / name / cell.replace(", ", "").replace(" ", "_")
        cmd = [sys.executable, "-m", "atc_torchrl", "evaluate", *arg, f"case={case}", f"env.traffic={traffic}",
               f"episodes={episodes}", f"num_envs={episodes}", f"aircraft={aircraft}", "seed=0",
               "env.compile=false", "progress=false", f"out={folder}"]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode:
            sys.exit(f"error: {' '.join(cmd[1:])}: {(run.stderr.strip().splitlines() or ['failed'])[-1]}")
        result = json.loads((folder / "result.json").read_text())
        found[cell] = {m: result[m] for m in result["modes"]}
        for mode, s in found[cell].items():
            print(f"{name:32s} {cell:12s} {mode:8s} {s['score_mean']:6.2f}  safe {s['safe_pct']:5.1f} %  "
                  f"man. {s['speed_manoeuvres_per_aircraft']:5.2f}  changes {s['speed_changes_per_aircraft']:5.2f}  "
                  f"delay {s['delay_s_per_aircraft']:6.0f} s", flush=True)
    return found


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policies", nargs="+", help="checkpoints (.pt) or scripted policies (rules, hold, oracle, ...)")
    ap.add_argument("--episodes", type=int, default=40, help="fresh episodes per cell (default 40)")
    ap.add_argument("--aircraft", type=int, default=30)
    ap.add_argument("--out", type=Path, default=Path("runs/screen"))
    args = ap.parse_args(argv)
    for source in args.policies:
        screen(source, args.episodes, args.out, args.aircraft)


if __name__ == "__main__":
    main()
