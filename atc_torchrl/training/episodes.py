"""Finished-episode bookkeeping: scores in the paper's order, the 150-episode rolling mean, convergence.

Convergence (the paper): the first training episode at which the mean of the last `window` scores equals the
aircraft count, i.e. their sum is exactly window x aircraft. Episodes are ordered by the step they end at,
ties by environment index.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from atc_torchrl.envs import STAT_KEYS


class EpisodeTracker:
    def __init__(self, aircraft: int, window: int = 150):
        self.aircraft, self.window = aircraft, window
        self.stats: dict[str, list[int]] = {k: [] for k in STAT_KEYS}
        self.converged_at: int | None = None  # 1-based episode index

    @property
    def episodes(self) -> int:
        return len(self.stats["score"])

    def add(self, batch: TensorDict) -> int:
        """Record the episodes that ended in a [E, T] batch; returns how many."""
        done = batch.get(("next", "done")).squeeze(-1)  # [E, T]
        if not done.any():
            return 0
        t_idx, e_idx = done.transpose(0, 1).nonzero(as_tuple=True)  # ordered by step, then env index
        stats = batch.get(("next", "stats"))
        for k in STAT_KEYS:
            self.stats[k] += stats.get(k)[e_idx, t_idx].tolist()
        self._check_convergence(len(t_idx))
        return len(t_idx)

    def _check_convergence(self, new: int):
        if self.converged_at is not None:
            return
        scores = self.stats["score"]
        target = self.window * self.aircraft
        for end in range(max(self.window, len(scores) - new + 1), len(scores) + 1):
            if sum(scores[end - self.window : end]) == target:
                self.converged_at = end
                return

    def rolling(self, key: str = "score") -> float:
        vals = self.stats[key][-self.window :]
        return sum(vals) / len(vals) if vals else float("nan")

    def rolling_by_sector(self, sectors: int) -> list[float]:
        """Each sector's rolling score: the mean of its own last `window` episodes (nan before any)."""
        out = []
        for i in range(sectors):
            vals = [s for s, sec in zip(self.stats["score"], self.stats["sector"]) if sec == i][-self.window:]
            out.append(sum(vals) / len(vals) if vals else float("nan"))
        return out

    def recent(self, key: str, n: int) -> float:
        vals = self.stats[key][-n:] if n else []
        return sum(vals) / len(vals) if vals else float("nan")

    def mean_steps(self, last: int = 50) -> float:
        """Mean length (decision steps) of the last episodes; inf before any."""
        steps = self.stats["steps"][-last:]
        return sum(steps) / len(steps) if steps else float("inf")

    def state_dict(self) -> dict:
        return {
            "stats": {k: torch.tensor(v, dtype=torch.long) for k, v in self.stats.items()},
            "converged_at": -1 if self.converged_at is None else self.converged_at,
        }

    def load_state_dict(self, sd: dict):
        n = len(sd["stats"]["score"])  # a key added since the checkpoint was written (sector): -1, unknown
        self.stats = {k: sd["stats"][k].tolist() if k in sd["stats"] else [-1] * n for k in STAT_KEYS}
        self.converged_at = None if int(sd["converged_at"]) < 0 else int(sd["converged_at"])
