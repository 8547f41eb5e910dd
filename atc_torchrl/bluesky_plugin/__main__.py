"""`python -m atc_torchrl.bluesky_plugin install | scenario | run` (docs/bluesky_plugin.md).

    python -m atc_torchrl.bluesky_plugin install                      # into ~/bluesky/plugins: BlueSky's GUI finds it
    python -m atc_torchrl.bluesky_plugin scenario policies/d2mav_a_case_A_seed0.pt --episodes 10 --out DIR
    python -m atc_torchrl.bluesky_plugin run docs/scenarios/*.scn     # headless, the scores as evaluate prints them
    python -m atc_torchrl.bluesky_plugin run FILE.scn --reso D2MAVA   # the policy as RESO D2MAVA; --reso MVP: MVP

`run` flies each scenario in an in-process headless BlueSky with the plugin loaded until every aircraft has
left, then prints the scores (a table on stderr, the result JSON as the last stdout line). Exit codes: 0, 2
for bad input, 1 when the plugin stopped on a failure.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import time
from pathlib import Path

from atc_torchrl.errors import ConfigError, SimulatorError

RESO = {  # --reso: BlueSky's conflict resolution beside its CD (the zone and look-ahead of the backend's MVP)
    "off": (),
    "MVP": None,  # the BlueSky backend's MVP_COMMANDS (speed only)
    "D2MAVA": ("RESO D2MAVA", "RFACH {rfach:g}", "DTLOOK {dtlook:g}"),
}
ADVISORIES = {"off": "advisories", "D2MAVA": "advisories, flown only by aircraft in conflict",
              "MVP": "none advised: MVP's own speed changes are not counted"}
LIMIT_S = 6 * 3600.0  # a scenario still flying after this much simulated time is reported unfinished


def install(workdir: str) -> Path:
    """Copy the plugin file into <workdir>/plugins, where BlueSky's plugin scan finds it."""
    from atc_torchrl.bluesky_plugin import PLUGIN_FILE

    target = Path(workdir).expanduser() / "plugins" / PLUGIN_FILE.name
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(PLUGIN_FILE, target)
    return target


def reso_commands(name: str) -> list[str]:
    from atc_torchrl.sim.bluesky import MVP_COMMANDS, MVP_DTLOOK_S, MVP_RFACH

    if name not in RESO:
        raise ConfigError(f"--reso {name}: choose one of {', '.join(RESO)}")
    cmds = MVP_COMMANDS if RESO[name] is None else RESO[name]
    return [c.format(rfach=MVP_RFACH, dtlook=MVP_DTLOOK_S) for c in cmds]


def fly(paths, reso: str = "off", limit_s: float = LIMIT_S) -> list[dict]:
    """Each scenario flown headless with the plugin -> its episode statistics (Episode.stats, wall_s)."""
    from atc_torchrl.bluesky_plugin import register
    from atc_torchrl.bluesky_plugin.controller import CONTROLLER
    from atc_torchrl.sim.bluesky import BlueSkySim

    register()  # before BlueSky's init: its plugin scan then finds ATCTORCHRL
    sim = BlueSkySim()  # BlueSky, initialised once per process (sim/bluesky.py)
    register()  # (BlueSky was already running in this process: added now)
    extra, out = reso_commands(reso), []
    for path in paths:
        if not Path(path).is_file():
            raise ConfigError(f"scenario {path}: no such file")
        t0 = time.perf_counter()
        try:
            sim.clear()
            sim.run([f"IC {Path(path).resolve()}"], record=False)  # BlueSky's IC: reset, then the file
            sim.run([], record=False)  # its commands at 00:00:00 (settings, PLUGIN ATCTORCHRL, POLICY, SECTOR)
            sim.run(extra, record=False)  # after the file's own settings (its RESO OFF)
            bs = sim.bs
            while not CONTROLLER.finished and bs.sim.simt < limit_s and not CONTROLLER.errors:
                bs.sim.step()
            if CONTROLLER.errors or CONTROLLER.episode is None:
                raise RuntimeError(f"scenario {path}: " + (CONTROLLER.errors or ["the plugin flew no aircraft"])[0])
            out.append({**CONTROLLER.episode.stats(), "scenario": str(path), "finished": CONTROLLER.finished,
                        "wall_s": time.perf_counter() - t0})
        finally:
            CONTROLLER.reset()  # off: BlueSky may fly other traffic in this process next (the backend, a test)
    return out


def summary(episodes: list[dict]) -> dict:
    """The evaluation's summary of these episodes (rollout.summarize, metrics.controller_metrics)."""
    from atc_torchrl.evaluation.metrics import controller_metrics
    from atc_torchrl.evaluation.rollout import summarize

    keys = [k for k, v in episodes[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    raw = {k: [e[k] for e in episodes] for k in keys}
    raw["actions"] = [sum(e["actions"][i] for e in episodes) for i in range(3)]
    n = len(episodes)
    s = {**summarize(raw), **controller_metrics(raw)}
    s["score_se"] = round(s["score_std"] / n ** 0.5, 4)
    s["bluesky_cd_los_aircraft_per_episode"] = round(sum(raw["bluesky_los_aircraft"]) / n, 4)
    s["bluesky_cd_los_pairs_per_episode"] = round(sum(raw["bluesky_los_pairs"]) / n, 4)
    s["speed_changes_per_episode"] = round(sum(raw["speed_changes"]) / n, 4)
    s["unfinished"] = sum(not e["finished"] for e in episodes)
    s["scores"] = raw["score"]
    return s


def print_table(s: dict, reso: str):
    a = s["action_fraction"]
    rows = [
        ("scenarios", f"{s['episodes']} flown by BlueSky with the ATCTORCHRL plugin, reso {reso}"
                      + (f", {s['unfinished']} unfinished" if s["unfinished"] else "")),
        ("score", f"{s['score_mean']:.3f} +- {s['score_std']:.3f} (standard error {s['score_se']:.3f})"),
        ("safe", f"{s['safe_pct']:.1f}% of aircraft (goal reached, no LOS)"),
        ("LOS / episode", f"{s['los_aircraft_per_episode']:.3f} aircraft, {s['los_pairs_per_episode']:.3f} pairs"),
        ("LOS / 100 aircraft", f"{s['los_per_100_aircraft']:.2f}"),
        ("BlueSky CD", f"{s['bluesky_cd_los_aircraft_per_episode']:.3f} aircraft, "
                       f"{s['bluesky_cd_los_pairs_per_episode']:.3f} pairs (its own detection, 3 nm zone)"),
        ("actions d/h/a", "/".join(f"{100 * a[k]:.1f}" for k in ("decelerate", "hold", "accelerate")) + " %"),
        ("speed changes", f"{s['speed_changes_per_aircraft']:.3f} per aircraft (" + ADVISORIES[reso] + ")"),
        ("manoeuvres", f"{s['speed_manoeuvres_per_aircraft']:.3f} per aircraft (runs of one advisory)"),
        ("delay", f"{s['delay_s_per_aircraft']:+.1f} s per aircraft (against its entry speed)"),
    ]
    width = max(len(k) for k, _ in rows)
    sys.stderr.write("".join(f"  {k:<{width}}  {v}\n" for k, v in rows))


def _number(text):
    """A number given on the command line as a number (2 -> 2.0), anything else as given (40/h)."""
    try:
        return float(text)
    except (TypeError, ValueError):
        return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m atc_torchrl.bluesky_plugin", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    i = sub.add_parser("install", help="copy the plugin into a BlueSky work directory's plugins/")
    i.add_argument("--workdir", default="~/bluesky", help="BlueSky's work directory (default ~/bluesky)")
    s = sub.add_parser("scenario", help="write scenario files of an evaluation's episodes")
    s.add_argument("policy", help="a shipped policy (policies/*.pt) or a checkpoint")
    s.add_argument("--out", required=True, help="folder for the .scn files")
    s.add_argument("--episodes", type=int, default=1)
    s.add_argument("--case", default=None, help="the sector (default: the policy's)")
    s.add_argument("--seed", type=int, default=None, help="evaluate's seed= (default: the policy's run seed)")
    s.add_argument("--aircraft", type=int, default=None, help="evaluate's aircraft= (default: the policy's)")
    s.add_argument("--traffic", default=None, help="evaluate's env.traffic= (e.g. 2, 40/h; default: the policy's)")
    r = sub.add_parser("run", help="fly scenarios headless with the plugin and print the scores")
    r.add_argument("scenarios", nargs="+")
    r.add_argument("--reso", default="off", help="BlueSky's resolution beside the plugin: off, MVP or D2MAVA")
    args = p.parse_args(argv)
    try:
        if args.cmd == "install":
            print(f"installed {install(args.workdir)}: start BlueSky, then PLUGIN ATCTORCHRL")
        elif args.cmd == "scenario":
            from atc_torchrl.bluesky_plugin.scenario import write_episodes

            if args.episodes < 1:
                raise ConfigError(f"--episodes {args.episodes}: must be a positive integer")
            env = {k: v for k, v in (("aircraft", args.aircraft), ("traffic", _number(args.traffic))) if v is not None}
            for path in write_episodes(args.policy, args.out, args.episodes, args.case, args.seed, **env):
                print(path)
        else:
            reso_commands(args.reso)  # a bad name: before BlueSky starts
            with contextlib.redirect_stdout(sys.stderr):  # BlueSky prints; stdout carries the result
                episodes = fly(args.scenarios, args.reso)
            s = summary(episodes)
            print_table(s, args.reso)
            print(json.dumps({"reso": args.reso, **s, "episodes_detail": episodes}))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SimulatorError as exc:  # BlueSky refused a scenario's command (its reply)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
