"""Measure in BlueSky the figures behind the fast backend's dynamics and check them against its configuration.

For each performance model (legacy, openap), A320 at FL250, BlueSky steps of 1 s:
  - initial speed: an aircraft created at 251 kt CAS (TAS read back);
  - acceleration and deceleration rate as a function of speed (a sweep from the envelope's floor to its ceiling
    and back), and the envelope itself (commanding far above / below it);
then compares with `atc_torchrl.sim.dynamics.make_dynamics(model)` and prints a markdown table.

    python scripts/calibrate_bluesky.py            # both models; exit code 1 if a figure is off tolerance
    python scripts/calibrate_bluesky.py --profile  # also print the measured rate profile (TAS kt, m/s^2)
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from atc_torchrl.sim.bluesky import KT, BlueSkySim
from atc_torchrl.sim.dynamics import make_dynamics

TOL_KT, TOL_RATE = 0.5, 0.005  # speeds (kt) and rates (m/s^2) must agree this well


def sweep(sim: BlueSkySim, acid: str, command_kt: float, seconds: int) -> np.ndarray:
    """[seconds + 1, 3]: TAS kt, CAS kt, acceleration m/s^2 after each 1 s step of `SPD acid command_kt`."""
    sim.run([f"SPD {acid} {command_kt}"], record=False)
    rows = []
    for i in range(seconds + 1):
        r = sim.read([acid])
        rows.append((r["tas"][0], r["cas"][0], r["acc"][0] * KT))
        sim.fly(1.0)
    return np.array(rows)


def measure(model: str) -> dict:
    sim = BlueSkySim(performance=model, sub_dt=1.0)
    sim.clear()
    d = make_dynamics(model)
    # Three aircraft far apart on parallel east-bound tracks: one climbs the speed range, one descends it.
    for i, acid in enumerate(("UP", "DOWN", "FLOOR")):
        lat = 30.0 + 3 * i
        sim.run([f"CRE {acid} A320 {lat} -120 90 {d.altitude_ft:.0f} {d.cas_init_kt}",
                 f"ADDWPT {acid} {lat} -60", f"LNAV {acid} ON", f"VNAV {acid} OFF"], record=False)
    sim.fly(1.0)
    init = sim.read(["UP"])
    up = sweep(sim, "UP", 600.0, 600)  # far above any envelope: climbs to the ceiling
    floor = sweep(sim, "FLOOR", 50.0, 600)  # far below: descends to the floor
    # From the ceiling down to the decelerate target (a command below the floor may be refused at the ceiling)
    sweep(sim, "DOWN", 600.0, 600)
    down = sweep(sim, "DOWN", d.cas_decel_target_kt, 900)

    def rates(rows, sign):
        """(TAS before the step, rate) of the full-rate 1 s steps (row i+1's acceleration made step i)."""
        moving = np.sign(rows[1:, 2]) == sign  # the last, partial step to the target has acceleration 0
        dv = np.diff(rows[:, 0]) * KT  # m/s per 1 s step
        return rows[:-1][moving, 0], np.abs(dv[moving])

    up_v, up_r = rates(up, 1)
    dn_v, dn_r = rates(down, -1)
    fl_v, fl_r = rates(floor, -1)
    return {
        "model": model,
        "tas_init": float(init["tas"][0]),
        "cas_init": float(init["cas"][0]),
        "cas_max": float(up[-1, 1]),
        "cas_min": float(floor[-1, 1]),
        "accel": (up_v, up_r),
        "decel": (np.concatenate([dn_v, fl_v]), np.concatenate([dn_r, fl_r])),
    }


def profile(v, r, step_kt=10.0):
    """Mean rate per TAS bin: [(tas_kt, rate_ms2), ...]."""
    edges = np.arange(np.floor(v.min() / step_kt) * step_kt, v.max() + step_kt, step_kt)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (v >= lo) & (v < hi)
        if sel.any():
            out.append((round(float(v[sel].mean()), 1), round(float(r[sel].mean()), 4)))
    return out


def model_rate(d, tas, accelerating):
    """The fast backend's rate (m/s^2) at these TAS values."""
    if d.rate_profile:
        pv, pr = np.array(d.rate_profile).T
        return np.interp(tas, pv, pr)
    return np.full_like(tas, d.accel_ms2 if accelerating else d.decel_ms2)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=["legacy", "openap"])
    p.add_argument("--profile", action="store_true", help="print the measured rate profile of each model")
    a = p.parse_args(argv)
    rows, ok = [], True
    for model in a.models:
        m, d = measure(model), make_dynamics(model)

        def check(name, measured, configured, tol, unit):
            nonlocal ok
            good = abs(measured - configured) <= tol
            ok &= good
            rows.append(f"| {model} | {name} | {measured:.3f} | {configured:.3f} | {unit} | {'ok' if good else 'OFF'} |")

        check("initial TAS (251 kt CAS)", m["tas_init"], d.tas_init, TOL_KT, "kt")
        check("envelope ceiling CAS", m["cas_max"], d.cas_max_kt, TOL_KT, "kt")
        check("envelope floor CAS", m["cas_min"], d.cas_min_kt, TOL_KT, "kt")
        for name, (v, r), acc in (("acceleration", m["accel"], True), ("deceleration", m["decel"], False)):
            err = np.abs(r - model_rate(d, v, acc))
            check(f"{name} rate, mean over the sweep", float(r.mean()), float(model_rate(d, v, acc).mean()), TOL_RATE, "m/s^2")
            check(f"{name} rate, worst 1 s step |error|", float(err.max()), 0.0, TOL_RATE * 4, "m/s^2")
            rows.append(f"| {model} | {name} rate range | {r.min():.3f}-{r.max():.3f} | | m/s^2 | |")
        if a.profile:
            v = np.concatenate([m["accel"][0], m["decel"][0]])
            r = np.concatenate([m["accel"][1], m["decel"][1]])
            print(f"{model} rate profile (TAS kt, m/s^2): {profile(v, r)}", file=sys.stderr)
    print("| model | figure | BlueSky 1.1.1 | fast backend | unit | |")
    print("|---|---|---|---|---|---|")
    print("\n".join(rows))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
