"""Figures (PNG, matplotlib): the learning curve of a run, as in the paper (150-episode rolling score).

    python -m atc_torchrl.evaluation.plots runs/<run>/checkpoints/last.pt [out.png]
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display needed
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402


def rolling(x: torch.Tensor, window: int) -> torch.Tensor:
    c = torch.cat([torch.zeros(1, dtype=torch.float64), x.double().cumsum(0)])
    n = torch.arange(1, len(x) + 1)
    lo = (n - window).clamp(min=0)
    return (c[n] - c[lo]) / (n - lo)


def learning_curve(scores, aircraft: int, out: str | Path, window: int = 150, converged_at=None, title=""):
    scores = torch.as_tensor(scores)
    fig, ax = plt.subplots(figsize=(7, 4))
    ep = torch.arange(1, len(scores) + 1)
    ax.plot(ep, scores, ".", ms=2, alpha=0.25, color="tab:blue", label="episode score")
    ax.plot(ep, rolling(scores, window), color="tab:blue", lw=2, label=f"{window}-episode rolling mean")
    ax.axhline(aircraft, color="grey", ls="--", lw=1, label="optimum")
    if converged_at:
        ax.axvline(converged_at, color="tab:green", lw=1, label=f"converged at {converged_at}")
    ax.set(xlabel="training episode", ylabel="aircraft reaching the goal without LOS", title=title)
    ax.set_ylim(0, aircraft + 1)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return Path(out)


def main(argv=None):
    from atc_torchrl.checkpoint import load_checkpoint
    import yaml

    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    ck = Path(argv[0])
    payload = load_checkpoint(ck)
    cfg = yaml.safe_load(payload["config"])
    tr = payload["tracker"]
    out = Path(argv[1]) if len(argv) > 1 else ck.parent.parent / "learning_curve.png"
    conv = int(tr["converged_at"])
    learning_curve(tr["stats"]["score"], cfg["env"]["aircraft"], out, cfg["convergence"]["window"],
                   conv if conv > 0 else None, f"{cfg['model']['name']} on case {cfg['env']['case']}")
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
