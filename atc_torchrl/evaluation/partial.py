"""Resumable evaluations: an evaluation that plays one episode at a time (BlueSky always does; 200 of its
episodes are most of an hour) saves what it has played after every finished episode, and a stopped one goes
on from there when the same evaluation is started again, with the same episodes and actions as one that
was never stopped.

Exact because, with one episode stream, everything that shapes the episodes still to come is two random
generators at an episode boundary: the environment's traffic draw (read before the step that ends an
episode: that step's reset draws the next one) and the sampling policy's. A batched evaluation (num_envs >
1) has episodes in flight at every instant; it is minutes long and simply starts over.

The file holds a fingerprint of the evaluation (policy, mode, env config, episodes, seeds): another
evaluation in the same folder, or a changed checkpoint, starts over instead of mixing results.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

import torch

log = logging.getLogger("atc_torchrl")
RESUMED = "resuming the evaluation after"  # the start of the line that says so (experiments pass it on)


def file_digest(path: str | Path) -> str:
    """sha256 of a file's bytes (a checkpoint's identity that survives a fresh clone's new mtimes)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def policy_generators(policy) -> list[torch.Generator]:
    """The generators a policy samples its actions from (none for greedy and scripted policies)."""
    mods = policy.modules() if isinstance(policy, torch.nn.Module) else [policy]
    return [m.generator for m in mods if isinstance(getattr(m, "generator", None), torch.Generator)]


class PartialEvaluation:
    """The episodes played so far of one evaluation stream, in `path`."""

    def __init__(self, path: str | Path, fingerprint: dict, env, policy):
        self.path, self.fingerprint = Path(path), _plain(fingerprint)
        self.env, self.generators = env, policy_generators(policy)

    def load(self) -> dict | None:
        """Restore the generators of a matching saved evaluation -> its state (stats lists, manoeuvres, actions,
        agent_steps, wall_s), or None to start over (no file, another evaluation's, or unreadable)."""
        if not self.path.is_file():
            return None
        try:
            saved = torch.load(self.path, map_location="cpu", weights_only=True)
        except Exception as exc:  # truncated or not ours: the evaluation starts over and overwrites it
            log.warning("partial evaluation %s unreadable (%s): starting over", self.path, type(exc).__name__)
            return None
        if not isinstance(saved, dict) or saved.get("fingerprint") != self.fingerprint:
            log.info("partial evaluation %s is of another evaluation: starting over", self.path)
            return None
        # The stats this environment reports, checked apart from the fingerprint (which leaves them out, so a
        # code change that adds a stat does not void every saved evaluation): a mismatch starts over.
        keys = set(self.env.observation_spec["stats"].keys())
        if set(saved["stats"]) != keys:
            log.warning("partial evaluation %s holds the stats %s, this environment reports %s: starting over",
                        self.path, sorted(saved["stats"]), sorted(keys))
            return None
        self.env.rng.set_state(saved["env_rng"])
        for g, s in zip(self.generators, saved["policy_rng"]):
            g.set_state(s)
        log.info("%s %d episodes (%s)", RESUMED, len(saved["stats"]["score"]), self.path)
        return saved

    def save(self, stats: dict, manoeuvres: list | None, actions: torch.Tensor, agent_steps: int, wall_s: float,
             env_rng: torch.Tensor):
        """After a finished episode; env_rng: the traffic generator's state before the step that ended it."""
        tmp = self.path.with_name(self.path.name + ".tmp")
        torch.save({"fingerprint": self.fingerprint, "stats": stats, "manoeuvres": manoeuvres,
                    "actions": actions.tolist(),
                    "agent_steps": agent_steps, "wall_s": wall_s, "env_rng": env_rng,
                    "policy_rng": [g.get_state() for g in self.generators]}, tmp)
        os.replace(tmp, self.path)  # a stop mid-write keeps the previous file


def _plain(obj):
    """The fingerprint as torch.load(weights_only=True) gives it back (tuples become lists)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj
