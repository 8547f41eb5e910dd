"""Weights-only files: a shipped policy (policies/NAME.pt) and a finished job's weights/{last,best}.pt, each a
run's checkpoint with the optimiser, RNG streams and in-flight episodes removed (checkpoint.WEIGHTS_ONLY kept).
They load in the evaluation CLI and start new runs (`init_from=`), but cannot `resume=`.

    python -m atc_torchrl experiments ship <run dir or checkpoint> policies/NAME.pt [--weights last|best]

Prints the row to add to policies/README.md.
"""

from __future__ import annotations

import json
from pathlib import Path

from atc_torchrl.errors import ConfigError

WEIGHTS = "weights"  # a finished job's folder of weights-only files (tracked; checkpoints/ is not)


def keep_weights(run: Path) -> list[Path]:
    """Write a finished run's weights-only files from its checkpoints/: weights/last.pt, and weights/best.pt
    where best.pt holds other weights (chosen at an earlier iteration) -> the files written. They are what the
    experiments evaluate, report and start runs from once the training state is gone."""
    from atc_torchrl.checkpoint import load_checkpoint, same_weights, save_checkpoint, weights_only

    written, kept = [], {}
    for name in ("last", "best"):
        ck = run / "checkpoints" / f"{name}.pt"
        if not ck.is_file():
            continue
        kept[name] = weights_only(load_checkpoint(ck), ck)
        if name == "best" and "last" in kept and same_weights(kept["best"]["loss"], kept["last"]["loss"]):
            (run / WEIGHTS / "best.pt").unlink(missing_ok=True)  # an earlier leg's, no longer the run's best
            continue
        written.append(save_checkpoint(run / WEIGHTS / f"{name}.pt", kept[name]))
    return written


def _source(src: Path, weights: str) -> tuple[Path, Path | None]:
    """(the checkpoint, the run folder or None): a run folder's checkpoints/ (its full state) or else its
    weights/ (a finished job of the experiments)."""
    if src.is_dir():
        for folder in ("checkpoints", WEIGHTS):
            if (src / folder / f"{weights}.pt").is_file():
                return src / folder / f"{weights}.pt", src
        raise ConfigError(f"{src}: no checkpoints/{weights}.pt or {WEIGHTS}/{weights}.pt; give a run folder of "
                          "train.py or the experiments (<out>/runs/<job>/), or a checkpoint file")
    run = src.parent.parent if src.parent.name in ("checkpoints", WEIGHTS) else None
    return src, run


def _experiment_eval(run: Path | None, weights: str) -> dict | None:
    """The performance experiment's evaluation of these weights (<out>/evals/<job>_<weights>_project/)."""
    if run is None or run.parent.name != "runs":
        return None
    path = run.parent.parent / "evals" / f"{run.name}_{weights}_project" / "result.json"
    return json.loads(path.read_text()) if path.is_file() else None


def ship(src: Path, dest: Path, weights: str = "last") -> str:
    """Write the weights-only file, check that the evaluation can load it -> the policies/README.md row."""
    from atc_torchrl.checkpoint import (
        checkpoint_config, load_checkpoint, network_from_checkpoint, save_checkpoint, weights_only,
    )

    ck, run = _source(Path(src), weights)
    payload = load_checkpoint(ck)
    kept = weights_only(payload, ck)
    if dest.suffix != ".pt":
        raise ConfigError(f"{dest}: the shipped file must end in .pt (e.g. policies/d2mav_a_case_A.pt)")
    save_checkpoint(dest, kept)
    network_from_checkpoint(load_checkpoint(dest), dest)  # loads as the evaluation loads it
    cfg = checkpoint_config(payload, ck)
    result = json.loads((run / "result.json").read_text()) if run and (run / "result.json").is_file() else {}
    conv = int(payload["tracker"]["converged_at"])
    job = result.get("job")
    how = ("`python train.py " + " ".join(job["overrides"]) + "`") if job else f"from {ck}"
    evaluated = result.get("eval") or _experiment_eval(run, ck.stem) or {}
    scores = " / ".join(f"{evaluated[m]['score_mean']:.2f} +- {evaluated[m]['score_std']:.3f}"
                        for m in ("sampled", "greedy") if m in evaluated)
    scores = (f"{scores} ({evaluated['sampled']['episodes']} fresh episodes)" if scores
              else f"evaluate: `python -m atc_torchrl evaluate checkpoint={dest}`")
    counters = payload["counters"]
    return (f"| `{dest.name}` | {cfg['model']['name']} | {cfg['env']['case']} | {how} | "
            f"{f'episode {conv:,}' if conv > 0 else 'not converged'} ({counters.get('wall_s', 0):,.0f} s, "
            f"{weights}.pt) | {scores} |")
