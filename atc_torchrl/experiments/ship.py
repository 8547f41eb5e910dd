"""A shipped policy: a run's last.pt (or best.pt) with the optimiser, RNG streams and in-flight episodes
removed; the config, the weights (`loss`), the counters and the episode record (`tracker`) kept. It loads in
the evaluation CLI (`python -m atc_torchrl.evaluate checkpoint=policies/NAME.pt`) and starts new runs
(`init_from=`), but cannot `resume=`.

    python -m atc_torchrl.experiments ship <run dir or checkpoint> policies/NAME.pt [--weights last|best]

Prints the row to add to policies/README.md.
"""

from __future__ import annotations

import json
from pathlib import Path

from atc_torchrl.errors import ConfigError

KEPT = ("config", "loss", "counters", "tracker")


def _source(src: Path, weights: str) -> tuple[Path, Path | None]:
    """(the checkpoint, the run folder or None)."""
    if src.is_dir():
        ck = src / "checkpoints" / f"{weights}.pt"
        if not ck.is_file():
            raise ConfigError(f"{src}: no checkpoints/{weights}.pt; give a run folder of train.py or the "
                              "experiments (<out>/runs/<job>/), or a checkpoint file")
        return ck, src
    run = src.parent.parent if src.parent.name == "checkpoints" else None
    return src, run


def _experiment_eval(run: Path | None, weights: str) -> dict | None:
    """The performance experiment's evaluation of these weights (<out>/evals/<job>_<weights>_project/)."""
    if run is None or run.parent.name != "runs":
        return None
    path = run.parent.parent / "evals" / f"{run.name}_{weights}_project" / "result.json"
    return json.loads(path.read_text()) if path.is_file() else None


def ship(src: Path, dest: Path, weights: str = "last") -> str:
    """Write the weights-only file, check that the evaluation can load it -> the policies/README.md row."""
    from atc_torchrl.checkpoint import checkpoint_config, load_checkpoint, network_from_checkpoint, save_checkpoint

    ck, run = _source(Path(src), weights)
    payload = load_checkpoint(ck)
    missing = [k for k in KEPT if k not in payload]
    if missing:
        raise ConfigError(f"checkpoint {ck}: lacks {', '.join(missing)}; ship a checkpoint written by training")
    if dest.suffix != ".pt":
        raise ConfigError(f"{dest}: the shipped file must end in .pt (e.g. policies/d2mav_a_case_A.pt)")
    save_checkpoint(dest, {k: payload[k] for k in KEPT})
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
              else f"evaluate: `python -m atc_torchrl.evaluate checkpoint={dest}`")
    counters = payload["counters"]
    return (f"| `{dest.name}` | {cfg['model']['name']} | {cfg['env']['case']} | {how} | "
            f"{f'episode {conv:,}' if conv > 0 else 'not converged'} ({counters.get('wall_s', 0):,.0f} s, "
            f"{weights}.pt) | {scores} |")
