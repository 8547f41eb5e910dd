"""The metrics a controller reads, from the per-episode statistics of play() (docs/evaluation.md).

    safe_pct                       aircraft that reached their goal without a loss of separation, % of aircraft
    los_per_100_aircraft           aircraft that lost separation, per 100 aircraft
    speed_changes_per_aircraft     decision steps with a speed-change advisory (the paper's R(a) count)
    speed_manoeuvres_per_aircraft  runs of one non-hold advisory (the clearances a controller would give)
    delay_s_per_aircraft           time flown minus the time to fly the same distance at the entry speed (s),
                                   over the aircraft that left (goal or removed); negative: early
    work_proxy_per_aircraft        sum of |TAS change| (kt) per aircraft: a proxy of the thrust work spent
                                   on speed control (not a fuel model)

BlueSky's MVP (env.bluesky.resolution=mvp_speed) changes speeds inside BlueSky while every advisory is hold:
its speed changes and manoeuvres are those BlueSky commanded (sim/bluesky.py COMMANDED_KEYS), in the same keys.
"""

from __future__ import annotations

KEYS = ("safe_pct", "los_per_100_aircraft", "speed_changes_per_aircraft", "speed_manoeuvres_per_aircraft",
        "delay_s_per_aircraft", "work_proxy_per_aircraft")


def commanded_by_bluesky(cfg: dict) -> bool:
    """Whether the speed changes of this evaluation happen inside BlueSky (its MVP), not in the advisories."""
    return cfg.get("simulator") == "bluesky" and (cfg.get("bluesky") or {}).get("resolution", "none") != "none"


def controller_metrics(raw: dict, rows=None, bluesky_commanded: bool = False) -> dict:
    """KEYS of the episodes `rows` (indices into raw's lists; None: all); a metric whose statistics the raw
    result lacks (an evaluation resumed from an older partial file) is None."""
    rows = range(len(raw["score"])) if rows is None else rows

    def total(key):
        vals = raw.get(key)
        return None if vals is None else sum(vals[i] for i in rows)

    def ratio(num, den, scale=1.0, digits=4):
        return None if num is None or not den else round(scale * num / den, digits)

    aircraft = total("aircraft")
    changes, manoeuvres = ("bluesky_speed_changes", "bluesky_speed_manoeuvres") if bluesky_commanded else (
        "speed_changes", "speed_manoeuvres")
    return {
        "safe_pct": ratio(total("score"), aircraft, 100.0, 2),
        "los_per_100_aircraft": ratio(total("los_aircraft"), aircraft, 100.0, 3),
        "speed_changes_per_aircraft": ratio(total(changes), aircraft),
        "speed_manoeuvres_per_aircraft": ratio(total(manoeuvres), aircraft),
        "delay_s_per_aircraft": ratio(total("delay_ds"), total("departed"), 0.1, 2),  # 0.1 s units
        "work_proxy_per_aircraft": ratio(total("tas_change_dkt"), aircraft, 0.1, 2),  # 0.1 kt units
    }
