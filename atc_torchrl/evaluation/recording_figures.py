"""The figures of a recorded episode (evaluation/recording.py): an animated GIF, a frame per decision instant, and
a one-page PNG summary. matplotlib, Agg backend (no display).

A frame shows the sector's routes, every active aircraft (a dot coloured by the advisory it got at that
instant, an arrow along its route, a circle of radius los_nm / 2: two circles touch when the aircraft are
los_nm apart), the pairs closer than near_nm (orange), and a loss of separation in the step that ended
there: both aircraft in red at the positions where they were removed, joined by a red line; earlier losses
stay as faint red crosses. The summary: the whole trajectories coloured by time with the non-hold advisories
along them, every LOS and near encounter on the map; the closest approach of any pair per step, the
advisories per step and the score over time.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import EllipseCollection, LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from PIL import Image  # noqa: E402
from tqdm import tqdm  # noqa: E402

from atc_torchrl.airspace.figure import draw_sector, sector_bounds  # noqa: E402
from atc_torchrl.evaluation.recording import ACTIONS, Episode  # noqa: E402

ADVICE_COLORS = np.array([[0.12, 0.47, 0.71], [0.45, 0.45, 0.45], [0.17, 0.63, 0.17], [0.0, 0.0, 0.0]])  # d, h, a, none
LOS_COLOR, NEAR_COLOR = "red", "darkorange"


def _clock(seconds: float) -> str:
    return f"{int(seconds // 60)}:{int(seconds % 60):02d}"


def _pairs_under(xy: np.ndarray, limit: float) -> list[tuple[int, int]]:
    """Index pairs (i < j) of the points xy [N, 2] closer than limit."""
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    return list(zip(*np.nonzero(np.triu(d < limit, 1))))


class FrameArtist:
    """One axes drawn frame after frame: static routes and legend, the traffic redrawn per frame."""

    def __init__(self, ep: Episode, title: str, near_nm: float, width_in: float = 6.4, dpi: int = 100):
        self.ep, self.title, self.near_nm = ep, title, near_nm
        lo, hi = sector_bounds(ep.sector)
        # fixed margins in inches around an equal-aspect map, so any sector fills the frame
        left, right, top, bottom = 0.75, 0.15, 0.6, 1.15
        ax_w = width_in - left - right
        ax_h = ax_w * (hi[1] - lo[1]) / (hi[0] - lo[0])
        height = ax_h + top + bottom
        self.fig = plt.figure(figsize=(width_in, height), dpi=dpi)
        self.ax = self.fig.add_axes((left / width_in, bottom / height, ax_w / width_in, ax_h / height))
        draw_sector(self.ax, ep.sector)
        self.arrow_nm = 0.035 * float(max(hi - lo))
        self.fig.legend(handles=legend_handles(ep, near_nm), loc="lower center", ncol=2, fontsize=7, frameon=False)
        self.dynamic = []

    def draw(self, f: int):
        for a in self.dynamic:
            a.remove()
        ep, ax, dyn = self.ep, self.ax, []
        on = np.nonzero(ep.active[f])[0]
        xy, hd = ep.position[f, on], ep.heading[f, on]
        colors = ADVICE_COLORS[ep.action[f, on]]  # NO_ACTION = -1: the last row, black
        near = [(on[i], on[j]) for i, j in _pairs_under(xy, self.near_nm)]
        lost = np.array(sorted({s for g, i, j in ep.los_pairs if g == f for s in (i, j)}), dtype=int)  # this step's
        edge = np.full(len(on), "0.55", dtype=object)
        edge[np.isin(on, [s for p in near for s in p])] = NEAR_COLOR
        for i, j in near:
            dyn += ax.plot(*ep.position[f, [i, j]].T, color=NEAR_COLOR, ls="--", lw=1, zorder=2)
        every = np.concatenate([on, lost])
        dyn.append(ax.add_collection(EllipseCollection(
            ep.los_nm, ep.los_nm, 0.0, units="xy", offsets=ep.position[f, every], offset_transform=ax.transData,
            facecolors="none", edgecolors=[*edge, *[LOS_COLOR] * len(lost)], linewidths=0.8, zorder=3)))
        dyn.append(ax.quiver(xy[:, 0], xy[:, 1], hd[:, 0], hd[:, 1], color=colors, angles="xy", scale_units="xy",
                             scale=1 / self.arrow_nm, width=0.004, headwidth=3, zorder=4))
        dyn.append(ax.scatter(xy[:, 0], xy[:, 1], s=14, c=colors, zorder=5))
        for k, p in zip(on, xy):  # slot numbers, as in the events JSON
            dyn.append(ax.annotate(str(k), p, xytext=(-4, 4), textcoords="offset points", fontsize=6, color="0.3",
                                   ha="right", zorder=5))
        earlier = [s for g, i, j in ep.los_pairs if g < f for s in ((g, i), (g, j))]
        if earlier:
            dyn.append(ax.scatter(*np.array([ep.position[g, s] for g, s in earlier]).T, marker="x", s=18,
                                  color=LOS_COLOR, alpha=0.35, zorder=2))
        for g, i, j in ep.los_pairs:
            if g == f:
                dyn += ax.plot(*ep.position[f, [i, j]].T, color=LOS_COLOR, lw=1.5, zorder=6)
        if len(lost):
            dyn.append(ax.scatter(*ep.position[f, lost].T, marker="X", s=60, color=LOS_COLOR, zorder=7))
        ax.set_title(f"{self.title}\nstep {f}/{ep.steps} | t = {_clock(f * ep.step_s)} | score {int(ep.score[f])}/"
                     f"{ep.aircraft} | LOS {int(ep.los_aircraft[f])} aircraft | {len(on)} in the sector", fontsize=9)
        self.dynamic = dyn


def legend_handles(ep: Episode, near_nm: float) -> list:
    dot = dict(marker="o", ls="none", ms=5)
    return [*(Line2D([], [], color=ADVICE_COLORS[a], label=name, **dot) for a, name in enumerate(ACTIONS)),
            Line2D([], [], marker="o", ls="none", ms=9, mfc="none", mec="0.55",
                   label=f"radius {ep.los_nm / 2:g} nm (los_nm/2): circles touch at {ep.los_nm:g} nm"),
            Line2D([], [], color=NEAR_COLOR, ls="--", label=f"pair < {near_nm:g} nm apart"),
            Line2D([], [], color=LOS_COLOR, marker="X", ls="-", label=f"LOS (< {ep.los_nm:g} nm) in this step"
                   + (": both removed" if ep.removed_on_los else ""))]


def gif_frames(ep: Episode, every: int) -> list[int]:
    """Every `every`-th frame, plus every frame with a LOS and the last one (a LOS is never skipped)."""
    return sorted({*range(0, ep.steps + 1, every), *(f for f, _, _ in ep.los_pairs), ep.steps})


LOS_PAUSE = 4  # a LOS frame stays this many frame times


def _blit_frames(art: FrameArtist, frames: list[int], progress: bool):
    """Each frame as a 64-colour palette image: the static figure is rendered once, then per frame only the
    traffic and the title are drawn over it (a whole savefig per frame is ~4x slower). Octree quantisation
    keeps the few saturated advisory colours (median cut merges them into greys)."""
    canvas, ax = art.fig.canvas, art.ax
    canvas.draw()
    background = canvas.copy_from_bbox(art.fig.bbox)
    for f in tqdm(frames, desc="gif frames", disable=not progress, leave=False, mininterval=1.0):
        art.draw(f)
        canvas.restore_region(background)
        for a in [*art.dynamic, ax.title]:
            ax.draw_artist(a)
        rgb = Image.frombuffer("RGBA", canvas.get_width_height(), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
        yield rgb.convert("RGB").quantize(64, method=Image.Quantize.FASTOCTREE)


def write_gif(ep: Episode, path, title: str, near_nm: float = 5.0, every: int = 1, dpi: int = 100,
              fps: int = 8, progress: bool = True) -> int:
    """The animation, a frame per `every` decision instants (see gif_frames) -> the number of frames."""
    frames = gif_frames(ep, every)
    art = FrameArtist(ep, title, near_nm, dpi=dpi)
    images = list(_blit_frames(art, frames, progress))
    plt.close(art.fig)
    los = {g for g, _, _ in ep.los_pairs}
    durations = [round(1000 / fps) * (LOS_PAUSE if f in los else 1) for f in frames]
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0)
    return len(frames)


def _map_panel(ax, ep: Episode, ev: dict):
    """Routes, where the non-hold advisories were given, every LOS and near encounter."""
    draw_sector(ax, ep.sector)
    for a, marker in ((0, "v"), (2, "^")):
        at = ep.action == a
        ax.scatter(*ep.position[at].T, marker=marker, s=10, color=ADVICE_COLORS[a], alpha=0.5, lw=0, zorder=3,
                   label=f"{ACTIONS[a]} advisory given")
    for k, e in enumerate(ev["near"]):
        mid = ep.position[e["step"], e["aircraft"]].mean(0)
        ax.scatter(*mid, s=80, facecolors="none", edgecolors=NEAR_COLOR, lw=1.5, zorder=4,
                   label=f"near encounter (< {ev['near_nm']:g} nm)" if k == 0 else None)
        ax.annotate(f"{e['closest_nm']:.1f} nm", mid, xytext=(5, 5), textcoords="offset points", fontsize=7,
                    color=NEAR_COLOR)
    for k, e in enumerate(ev["los"]):
        xy = ep.position[e["step"], e["aircraft"]]
        ax.scatter(*xy.T, marker="X", s=60, color=LOS_COLOR, zorder=5,
                   label=f"loss of separation (< {ep.los_nm:g} nm)" if k == 0 else None)
        ax.annotate(f"LOS {_clock(e['time_s'])}", xy[0], xytext=(5, -10), textcoords="offset points", fontsize=7,
                    color=LOS_COLOR)
    ax.legend(loc="best", fontsize=7)
    ax.set_title("the sector: advisories and events", fontsize=9)


def _series_panels(axes, ep: Episode, ev: dict):
    """Closest approach of any pair per step, advisories per step, score so far."""
    minutes = np.arange(ep.steps + 1) * ep.step_s / 60
    ax1, ax2, ax3 = axes
    d = ep.closest.min(axis=(1, 2)) if ep.steps else np.zeros(0)
    ax1.plot(minutes[1:], np.where(np.isfinite(d), d, np.nan), color="0.2", lw=1)
    ax1.axhline(ep.los_nm, color=LOS_COLOR, lw=1, ls="--", label=f"LOS {ep.los_nm:g} nm")
    ax1.axhline(ev["near_nm"], color=NEAR_COLOR, lw=1, ls=":", label=f"near {ev['near_nm']:g} nm")
    if ev["los"]:
        ax1.scatter([e["time_s"] / 60 for e in ev["los"]], [e["closest_nm"] for e in ev["los"]], marker="X",
                    color=LOS_COLOR, zorder=3)
    ax1.set(ylim=(0, 4 * ev["near_nm"]), ylabel="nm")
    ax1.set_title("closest approach of any pair within each step", fontsize=9)
    ax1.legend(fontsize=7, loc="upper right")
    counts = [((ep.action == a) & ep.active).sum(1) for a in range(3)]
    ax2.stackplot(minutes, *counts, colors=ADVICE_COLORS[:3], labels=ACTIONS, step="post")
    ax2.set(ylabel="aircraft")
    ax2.set_title("advisories per step", fontsize=9)
    ax2.legend(fontsize=7, loc="upper right")
    ax3.step(minutes, ep.score, where="post", color="tab:green", label="score (goal, no LOS)")
    ax3.step(minutes, ep.los_aircraft, where="post", color=LOS_COLOR, label="aircraft in a LOS")
    ax3.step(minutes, ep.active.sum(1), where="post", color="0.5", label="in the sector")
    ax3.set(xlabel="time (min)", ylabel="aircraft")
    ax3.set_title("score so far", fontsize=9)
    ax3.legend(fontsize=7, loc="upper left")


def _time_space(ax, ep: Episode, r: int, ev: dict):
    """Route r's aircraft as distance flown against time, each step coloured by its advisory; the route's
    crossings as dotted lines; LOS and near encounters of its aircraft marked."""
    minutes = np.arange(ep.steps + 1) * ep.step_s / 60
    on = ep.active[:-1] & (ep.route == r)[None]  # [T, M]: the step f -> f+1 of an aircraft of this route
    pts = np.stack([np.broadcast_to(minutes[:, None], ep.s.shape), ep.s], axis=-1)  # [F, M, 2]
    seg = np.stack([pts[:-1], pts[1:]], axis=2)[on]
    ax.add_collection(LineCollection(seg, colors=ADVICE_COLORS[ep.action[:-1][on]], lw=1.2))
    sec = ep.sector
    for c in sec.crossings:
        if r in (c.route_a, c.route_b):
            other, s_r = (c.route_b, c.s_a) if r == c.route_a else (c.route_a, c.s_b)
            ax.axhline(s_r, color="0.6", ls=":", lw=1)
            ax.text(minutes[-1], s_r, f"x {sec.route_names[other]}", fontsize=7, color="0.4", ha="right", va="bottom")
    for key, color, marker in (("near", NEAR_COLOR, "o"), ("los", LOS_COLOR, "X")):
        hits = [(e["step"], i) for e in ev[key] for i in e["aircraft"] if ep.route[i] == r]
        if hits:
            f, i = np.array(hits).T
            ax.scatter(minutes[f], ep.s[f, i], marker=marker, s=40, color=color, zorder=3,
                       facecolors="none" if key == "near" else color)
    ax.set(xlim=(0, minutes[-1]), ylim=(0, float(sec.route_length[r])), xlabel="time (min)")
    ax.set_title(f"route {sec.route_names[r]}: distance flown", fontsize=9)


def write_summary(ep: Episode, path, title: str, ev: dict, dpi: int = 100) -> Path:
    """The one-page summary PNG: the map and three time series on top, a time-space diagram per route below."""
    lo, hi = sector_bounds(ep.sector)
    aspect = (hi[1] - lo[1]) / (hi[0] - lo[0])
    routes = ep.sector.num_routes
    cols = min(routes, 4)
    ts_rows = -(-routes // cols)
    wide = aspect < 0.6  # a wide sector: the map across the top, the series in a row under it
    top_h = 12 * aspect + 2.6 if wide else 6.0
    fig = plt.figure(figsize=(12, top_h + 2.8 * ts_rows + 0.8))
    top, bottom = fig.subfigures(2, 1, height_ratios=[top_h, 2.8 * ts_rows])
    if wide:
        upper, lower = top.subfigures(2, 1, height_ratios=[12 * aspect, 2.6])
        _map_panel(upper.subplots(), ep, ev)
        series = lower.subplots(1, 3)
        _series_panels(series, ep, ev)
        for a in series[:2]:
            a.set_xlabel("time (min)")
    else:
        gs = top.add_gridspec(3, 2, width_ratios=[1.15, 1], hspace=0.55)
        _map_panel(top.add_subplot(gs[:, 0]), ep, ev)
        axes = [top.add_subplot(gs[i, 1]) for i in range(3)]
        for a in axes[1:]:
            a.sharex(axes[0])
        _series_panels(axes, ep, ev)
    ts = np.atleast_1d(bottom.subplots(ts_rows, cols, squeeze=False).ravel())
    for r, ax in enumerate(ts):
        if r < routes:
            _time_space(ax, ep, r, ev)
        else:
            ax.set_axis_off()
    ts[0].set_ylabel("nm along the route")
    s = ep.stats
    fig.suptitle(f"{title}\nscore {s['score']}/{s['aircraft']}, {s['los_aircraft']} aircraft in {s['los_pairs']} LOS "
                 f"pairs, {len(ev['near'])} near encounters, {s['speed_changes']} speed changes, {ep.steps} steps "
                 f"({_clock(ep.steps * ep.step_s)})", fontsize=11, y=1.0 + 0.35 / fig.get_figheight())
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return Path(path)
