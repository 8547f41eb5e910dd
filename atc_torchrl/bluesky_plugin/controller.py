"""The plugin's controller: a trained policy's speed advisories inside BlueSky's own simulation loop, and the
project's scores of the traffic it controls (docs/bluesky_plugin.md).

The live sector is an `ATCEnv` whose simulator is `LiveSim` (live.py): its state is the traffic on the
sector's routes, read from BlueSky's arrays. Every env.step_s (12 s) of simulated time, a decision: the env
steps over the interval BlueSky flew (the env's own step: LOS on BlueSky's 1 s track, departures, the
aircraft that reached their goal or lost separation deleted as `evaluate` deletes them), the aircraft that
appeared on the routes enter as the env's aircraft enter, the env observes, the policy acts (greedy), and
the advisories go out as the BlueSky backend sends them: a SPD to every aircraft (decelerate / accelerate:
the target CAS, hold: its current CAS). With `RESO D2MAVA` selected the same advisories are the conflict
resolution's speeds instead (resolution.py); with another method selected (`RESO MVP`) or no policy the
plugin only scores.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from atc_torchrl.errors import ConfigError

USAGE = ("ATCTORCHRL POLICY file.pt|OFF, ATCTORCHRL SECTOR case|file.yaml (none: the routes flown now), "
         "ATCTORCHRL [SCORE], ATCTORCHRL OFF")
_POLICIES: dict = {}  # (path, mtime) -> (policy, env fields): a scenario per episode reloads nothing


def _echo(text: str, error: bool = False):
    import bluesky as bs
    import bluesky.stack.simstack as simstack

    simstack.echo(text, bs.BS_FUNERR if error else bs.BS_OK)  # the console; headless: the runner's capture


def resolve_path(path: str) -> Path:
    """A file as given, else relative to the repository (policies/..., docs/scenarios/... in a checkout)."""
    p = Path(path).expanduser()
    if not p.exists() and not p.is_absolute():
        p = Path(__file__).resolve().parents[2] / path
    if not p.is_file():
        raise ConfigError(f"ATCTORCHRL POLICY {path}: no such file; give a shipped policy (policies/*.pt) or a "
                          "checkpoint (runs/.../checkpoints/best.pt)")
    return p


def load_policy(path: str):
    """-> (greedy TensorDict policy, the env fields it was trained with): a checkpoint or shipped policy, as
    `evaluate checkpoint=... mode=greedy` plays it; an .onnx file through atc_torchrl.interop."""
    p = resolve_path(path)
    key = (str(p.resolve()), p.stat().st_mtime)
    if key not in _POLICIES:
        if p.suffix == ".onnx":  # an exported policy run by onnxruntime (atc_torchrl/interop): the same actions
            from atc_torchrl.interop.onnx_policy import OnnxPolicy
            from atc_torchrl.interop.policy import TensorDictPolicy

            try:
                onnx = OnnxPolicy(p)
            except ImportError as exc:
                raise ConfigError(f"ATCTORCHRL POLICY {path}: an ONNX policy needs onnxruntime: pip install -e "
                                  f'".[interop]" ({exc})') from None
            _POLICIES[key] = TensorDictPolicy(onnx), onnx.metadata.get("env") or None
        else:
            from atc_torchrl.evaluation.rollout import LogitsPolicy
            from atc_torchrl.interop.policy import load_network

            net, train_cfg = load_network(p)
            _POLICIES[key] = LogitsPolicy(net, greedy=True), asdict(train_cfg.env)
    return _POLICIES[key]


class Controller:
    """The plugin's state: the policy and sector commanded, the live episode, the decision clock."""

    def __init__(self):
        self.reset()

    def reset(self):
        """BlueSky's reset (IC, RESET): everything off, as BlueSky's own RESO is."""
        self.policy = self.policy_name = None
        self.env_fields = None  # the policy's env (None: the default EnvConfig)
        self.case = None
        self.episode = None
        self.next_t = None  # simulated time of the next decision (None: the first preupdate)
        self.t0 = 0.0  # simulated time of the episode's first decision
        self.finished = False
        self.errors: list[str] = []

    # ----- the stack command ------------------------------------------------------------------------------
    def command(self, cmd: str = "", arg: str = ""):
        """ATCTORCHRL POLICY|SECTOR|SCORE|OFF [arg]: BlueSky's stack function (True/False, message)."""
        try:
            return self._command(cmd.upper(), arg.strip())
        except ConfigError as exc:
            self.errors.append(str(exc))
            return False, str(exc)

    def _command(self, cmd: str, arg: str):
        if cmd == "POLICY":
            if arg.upper() in ("", "OFF"):
                self.policy = self.policy_name = self.env_fields = None
            else:
                self.policy, self.env_fields = load_policy(arg)
                self.policy_name = arg
            self._restart()
            return True, f"ATCTORCHRL: policy {self.policy_name or 'off (scoring only)'}"
        if cmd == "SECTOR":
            if not arg:
                import bluesky as bs

                from atc_torchrl.bluesky_plugin.live import sector_from_traffic

                arg = sector_from_traffic(bs.traf)
                if not arg:
                    return False, "ATCTORCHRL SECTOR: no aircraft with a flight plan to take the routes from"
            from atc_torchrl.airspace import resolve_case

            resolve_case(arg)  # a bad case or file: one error now
            self.case = arg
            self._restart()
            return True, f"ATCTORCHRL: sector {arg}, advisories every decision step from the next one"
        if cmd == "OFF":
            self.reset()
            return True, "ATCTORCHRL: off"
        if cmd in ("", "SCORE", "STATUS"):
            return True, self.status()
        return False, f"ATCTORCHRL: unknown command {cmd!r}; {USAGE}"

    def _restart(self):
        """A new policy or sector: a new episode from the next decision on (its scores start afresh)."""
        self.episode, self.next_t, self.finished = None, None, False

    # ----- BlueSky's hooks (every simulation step) ---------------------------------------------------------
    def preupdate(self):
        """Before BlueSky moves the traffic: a decision when one is due (every env.step_s of simulated time)."""
        if self.case is None or self.finished:
            return
        import bluesky as bs

        simt = bs.sim.simt
        if self.next_t is not None and simt < self.next_t - 1e-6:
            return
        try:
            if self.episode is None:
                from atc_torchrl.bluesky_plugin.episode import Episode

                self.episode = Episode(self.case, self.env_fields, self.policy)
                self.t0 = simt
            self.episode.decide(self.mode())
            self.next_t = self.t0 + self.episode.step_s * self.episode.steps
            if self.episode.over(bs):
                self.finished = True
                _echo("ATCTORCHRL: every aircraft has left; " + self.status())
        except Exception as exc:  # never take BlueSky's loop down: report, and stop advising
            msg = f"ATCTORCHRL stopped at t = {simt:.0f} s: {type(exc).__name__}: {exc}"
            self.errors.append(msg)
            self.case, self.episode = None, None
            _echo(msg, error=True)

    def update(self):
        """After BlueSky moved the traffic: the advised aircraft's track (the LOS check), the referee."""
        if self.episode is not None:
            self.episode.sim.record()

    def mode(self) -> str:
        """advise (SPD to every aircraft), reso (RESO D2MAVA: the conflict resolution flies them) or watch
        (no policy, or another resolution method has the aircraft: score only)."""
        from bluesky.traffic.asas import ConflictResolution

        selected = ConflictResolution.selected()  # (by name: resolution.py imports this module)
        if self.policy is None:
            return "watch"
        return ("reso" if selected.__name__ == "D2MAVA" else "advise" if selected is ConflictResolution
                else "watch")

    # ----- what the resolution method and the user read ----------------------------------------------------
    def resolution_speeds(self, ownship):
        """TAS (m/s) per aircraft for RESO D2MAVA: the last decision's advised speed, the autopilot's where
        none (an aircraft off the sector's routes, or one that entered since)."""
        import numpy as np

        tas = np.array(ownship.ap.tas, dtype=float)
        advised = self.episode.reso_tas if self.episode is not None else {}
        if advised:
            idx = np.asarray(ownship.id2idx(list(advised)), dtype=np.int64)
            vals = np.fromiter(advised.values(), float, len(advised))
            tas[idx[idx >= 0]] = vals[idx >= 0]
        return tas

    def status(self) -> str:
        ep = self.episode
        head = (f"ATCTORCHRL: policy {self.policy_name or 'none'}, sector {self.case or 'none'}, mode "
                f"{self.mode() if self.case else 'off'}")
        if ep is None:
            return head
        s = ep.stats()
        return (f"{head}; {ep.steps} decisions, {s['aircraft']} aircraft ({int(ep.active.sum())} flying): "
                f"safe {s['score']}, LOS {s['los_aircraft']} aircraft / {s['los_pairs']} pairs (BlueSky CD "
                f"{s['bluesky_los_aircraft']} / {s['bluesky_los_pairs']}), advisories d/h/a "
                + "/".join(str(a) for a in ep.actions))


CONTROLLER = Controller()  # BlueSky runs one simulation per process: one controller
