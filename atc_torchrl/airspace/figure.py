"""Sector maps: the routes (direction of travel, names, lengths), their crossings (angles), shared stretches
(merges, diverges) and arrival streams' entry points, one panel per sector; the replay figures draw their
routes with the same function. The command previews any case or sector file:

    python -m atc_torchrl.airspace.figure OUT.png [A B C D generated:N-M | path/to/sector.yaml ...]   (default: A B C)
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
SHARED_COLOR = "tab:blue"  # a stretch two routes fly together
MARKS = {"crossing": dict(marker="+", s=40, color="0.45", lw=1),
         "merge": dict(marker="v", s=36, color="tab:blue", lw=0),
         "diverge": dict(marker="^", s=36, color="tab:orange", lw=0),
         "entry": dict(marker="o", s=22, facecolor="white", edgecolor="0.3", lw=1)}


def _point(sector, r, s):
    xy, cum = sector.waypoints_xy[r], sector.cum_dist[r]
    return np.interp(s, cum, xy[:, 0]), np.interp(s, cum, xy[:, 1])


def topology_points(sector: Sector) -> dict:
    """{"merge" | "diverge" | "entry": [(x, y)]}: where shared stretches begin inside the routes (merges), end
    before either route does (diverges), and where each arrival stream enters."""
    out = {"merge": [], "diverge": [], "entry": [tuple(sector.waypoints_xy[st[0]][0]) for st in sector.streams]}
    for sh in sector.shared:
        if sh.a0 > 0 or sh.b0 > 0:
            out["merge"].append(_point(sector, sh.route_a, sh.a0))
        if sh.a1 < sector.route_length[sh.route_a] - 1e-6 and sh.b1 < sector.route_length[sh.route_b] - 1e-6:
            out["diverge"].append(_point(sector, sh.route_a, sh.a1))
    return out


def sector_bounds(sector: Sector, margin: float = 8.0):
    pts = np.concatenate(sector.waypoints_xy)
    return pts.min(0) - margin, pts.max(0) + margin


def draw_sector(ax, sector: Sector, details: bool = False, margin: float = 8.0):
    """Routes (grey, an arrow at the end along the direction of travel, the name at the start), crossings (+),
    shared stretches (blue) with their merge and diverge points (triangles); details: each route's length, each
    crossing's angle, and each arrival stream's entry point (circle; one name for the routes of a stream)."""
    span = np.ptp(np.concatenate(sector.waypoints_xy), 0).max()
    first = {st[0]: st for st in sector.streams}
    for r, (name, xy, length) in enumerate(zip(sector.route_names, sector.waypoints_xy, sector.route_length)):
        ax.plot(xy[:, 0], xy[:, 1], color=ROUTE_COLOR, lw=2.5, zorder=1, solid_capstyle="round")
        back = 0.04 * span * (xy[-1] - xy[-2]) / np.linalg.norm(xy[-1] - xy[-2])
        ax.annotate("", xy=xy[-1], xytext=xy[-1] - back, arrowprops=dict(arrowstyle="-|>", color="0.6", lw=1.5),
                    zorder=1)
        if r in first:  # the routes of one stream start at one point: one label
            names = "/".join(sector.route_names[b] for b in first[r])
            label = f" {names}" + (f" ({length:.1f} nm)" if details and len(first[r]) == 1 else "")
            ax.text(*xy[0], label, fontsize=8, color="0.35", ha="left", va="bottom", zorder=1)
    for sh in sector.shared:
        cum, xy = sector.cum_dist[sh.route_a], sector.waypoints_xy[sh.route_a]
        inside = (cum > sh.a0) & (cum < sh.a1)
        part = np.array([_point(sector, sh.route_a, sh.a0), *xy[inside], _point(sector, sh.route_a, sh.a1)])
        ax.plot(part[:, 0], part[:, 1], color=SHARED_COLOR, lw=2.5, alpha=0.45, zorder=1, solid_capstyle="round")
    points = topology_points(sector)
    for kind in ("merge", "diverge") + (("entry",) if details else ()):
        if points[kind]:
            ax.scatter(*np.array(points[kind]).T, zorder=3, **MARKS[kind])
    if sector.crossings:
        ax.scatter([c.x for c in sector.crossings], [c.y for c in sector.crossings], zorder=2, **MARKS["crossing"])
        if details:
            for c in sector.crossings:
                ax.text(c.x, c.y, f"  {c.angle_deg:.0f}°", fontsize=7, color="0.3", va="top", zorder=2)
    lo, hi = sector_bounds(sector, margin)
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal", xlabel="x east (nm)", ylabel="y north (nm)")


def sectors_png(sectors: list[Sector], path: str | Path, dpi: int = 120, cols: int | None = None) -> Path:
    """One panel per sector (cols a row; default: one row up to 4, else 4), its name, routes, crossings, merges
    and diverges in the title; a legend of the markers where any sector has a shared stretch."""
    cols = cols or (len(sectors) if len(sectors) <= 4 else 4)
    rows = -(-len(sectors) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 4.4 * rows), squeeze=False)
    for ax, sec in zip(axes.flat, sectors):
        draw_sector(ax, sec, details=True)
        pts = topology_points(sec)
        extra = "".join(f", {len(pts[k])} {k}{'s' if len(pts[k]) != 1 else ''}" for k in ("merge", "diverge")
                        if pts[k])
        ax.set_title(f"{'case ' if sec.name in ('A', 'B', 'C') else ''}{sec.name}: {sec.num_routes} routes, "
                     f"{len(sec.crossings)} crossing{'s' if len(sec.crossings) != 1 else ''}{extra}", fontsize=10)
    for ax in axes.flat[len(sectors):]:
        ax.axis("off")
    if any(sec.shared for sec in sectors):
        handles = [plt.Line2D([], [], color=SHARED_COLOR, lw=2.5, alpha=0.45, label="shared stretch")]
        handles += [plt.scatter([], [], label=label, **MARKS[k]) for k, label in
                    (("crossing", "crossing"), ("merge", "merge point"), ("diverge", "diverge point"),
                     ("entry", "arrival stream entry"))]
        fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=9, frameon=False)
        fig.tight_layout(rect=(0, 0.04, 1, 1))
    else:
        fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    from atc_torchrl.airspace.catalog import resolve_case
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
