"""Sector maps: the routes (direction of travel, names, lengths) and their crossings (angles), one panel per
sector; the replay figures draw their routes with the same function. The command previews any case or
sector file:

    python -m atc_torchrl.airspace.figure OUT.png [A B C D | path/to/sector.yaml ...]   (default: A B C)
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from atc_torchrl.airspace.sector import Sector  # noqa: E402

ROUTE_COLOR = "0.8"


def sector_bounds(sector: Sector, margin: float = 8.0):
    pts = np.concatenate(sector.waypoints_xy)
    return pts.min(0) - margin, pts.max(0) + margin


def draw_sector(ax, sector: Sector, details: bool = False, margin: float = 8.0):
    """Routes (grey, an arrow at the end along the direction of travel, the name at the start), crossings (+);
    details: each route's length and each crossing's angle written beside them."""
    span = np.ptp(np.concatenate(sector.waypoints_xy), 0).max()
    for name, xy, length in zip(sector.route_names, sector.waypoints_xy, sector.route_length):
        ax.plot(xy[:, 0], xy[:, 1], color=ROUTE_COLOR, lw=2.5, zorder=1, solid_capstyle="round")
        back = 0.04 * span * (xy[-1] - xy[-2]) / np.linalg.norm(xy[-1] - xy[-2])
        ax.annotate("", xy=xy[-1], xytext=xy[-1] - back, arrowprops=dict(arrowstyle="-|>", color="0.6", lw=1.5),
                    zorder=1)
        label = f" {name}" + (f" ({length:.1f} nm)" if details else "")
        ax.text(*xy[0], label, fontsize=8, color="0.35", ha="left", va="bottom", zorder=1)
    if sector.crossings:
        ax.scatter([c.x for c in sector.crossings], [c.y for c in sector.crossings], marker="+", s=40, color="0.45",
                   lw=1, zorder=2)
        if details:
            for c in sector.crossings:
                ax.text(c.x, c.y, f"  {c.angle_deg:.0f}°", fontsize=7, color="0.3", va="top", zorder=2)
    lo, hi = sector_bounds(sector, margin)
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal", xlabel="x east (nm)", ylabel="y north (nm)")


def sectors_png(sectors: list[Sector], path: str | Path, dpi: int = 120) -> Path:
    """One panel per sector, its name, routes and crossing count in the title."""
    fig, axes = plt.subplots(1, len(sectors), figsize=(4.6 * len(sectors), 4.4), squeeze=False)
    for ax, sec in zip(axes[0], sectors):
        draw_sector(ax, sec, details=True)
        ax.set_title(f"case {sec.name}: {sec.num_routes} routes, {len(sec.crossings)} crossing"
                     f"{'s' if len(sec.crossings) != 1 else ''}", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    from atc_torchrl.airspace.sector import resolve_case
    from atc_torchrl.errors import ConfigError

    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        sys.stderr.write(__doc__)
        return 0 if argv else 2
    try:
        sectors = [sec for case in (argv[1:] or ["A", "B", "C"]) for sec in resolve_case(case)]  # D: its three
    except ConfigError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    print(sectors_png(sectors, argv[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
