"""Throughput of the full PPO loop (collection + GAE + update) on the default config, in this process.

    python scripts/benchmark_train.py [--iterations 10] [--warmup 4] [--bf16 auto|true|false] [--workers 0] [overrides ...]
    python scripts/benchmark_train.py --iterations 3 model.enc_dim=16 model.hidden_dim=32 +case=B

Runs train() (atc_torchrl/training/trainer.py) on the composed Hydra config (conf/, default case A) for a few
iterations, timing collection, GAE and the PPO update of every iteration (the first `--warmup` iterations,
which include torch.compile and allocator warm-up, are left out of the rates). Then:

- measures this machine's matrix-multiply rate: torch.mm of 2048 x 2048 matrices (8192 on a GPU, with
  device=cuda: the run's device), fp32 and bf16, best of
  a few repetitions, on the same thread count as the learner;
- counts the network's FLOPs (2 per multiply-add) per forward pass of one agent-step for D2MAV-A: the
  ownship and intruder encoders, the bilinear attention scores and context over the K intruders, W2, the
  two trunk layers and the head. Every call of the network is recorded (a forward hook: rows and K as
  actually computed, so padding and empty slots count where the code computes them), in collection, GAE
  and the update; a call with gradients counts 3x (forward + backward). With worker processes the
  collection runs elsewhere and is estimated as one forward per agent-step at the batch's largest K;
- prints the achieved FLOP rate and its fraction of the measured matmul rate.

An agent-step is one decision of one active aircraft. The machine may be shared: the load average at the
start and end is part of the result. Prints a table on stderr and the JSON line on stdout (also
<out>/result.json, default runs/benchmark_train/).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing too

from atc_torchrl.training.hooks import Hook  # noqa: E402
from atc_torchrl.utils.hardware import native_bf16, synchronize, use_bf16  # noqa: E402
from atc_torchrl.utils.report import emit_result, setup_logging  # noqa: E402


# ----- machine ---------------------------------------------------------------------------------------------
def matmul_rate(dtype: torch.dtype, n: int = 2048, reps: int = 5, device=torch.device("cpu")) -> float:
    """Best GFLOP/s of torch.mm(n x n, n x n) on `device` over `reps` runs after one warm-up."""
    n = n * 4 if device.type == "cuda" else n  # a GPU needs larger products to reach its rate
    a, b = torch.randn(n, n, device=device).to(dtype), torch.randn(n, n, device=device).to(dtype)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(reps):
        synchronize(device)
        t0 = time.perf_counter()
        torch.mm(a, b)
        synchronize(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def loadavg() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


# ----- the network's arithmetic ----------------------------------------------------------------------------
def d2mav_a_flops(model: dict, k: float) -> float:
    """FLOPs of one forward pass of D2MAV-A for one agent-step with k intruder slots (2 per multiply-add)."""
    e = int(model.get("enc_dim", 128))
    a = int(model.get("attn_dim") or e)
    h = int(model.get("hidden_dim", 256))
    n_out = int(model.get("n_actions", 3)) + 1
    macs = (
        5 * e  # ownship encoder
        + k * 7 * e  # intruder encoder, every intruder slot
        + e * e  # q = W1^T s
        + k * e  # scores q . h_i
        + k * e  # context sum_i eta_i h_i
        + e * a  # W2
        + (e + a) * h + h * h  # trunk
        + h * n_out  # head: 3 logits + value
    )
    return 2.0 * macs


# ----- instrumented run ------------------------------------------------------------------------------------
class Probe(Hook):
    """A trainer hook (atc_torchrl/training/hooks.py): times the collect, advantages (GAE) and update phases
    of every iteration and records the shapes of their work; a global forward hook counts every call of the
    network, attributed to the phase the trainer is in."""

    def __init__(self, model: dict):
        from atc_torchrl.models.common import IntruderPolicyNet

        self.model, self.iters, self._net_cls = model, [], IntruderPolicyNet
        self.trainer, self.hook, self.t0 = None, None, {}
        self.work = self._fresh()

    @staticmethod
    def _fresh():
        return {p: {"flops": 0.0, "rows": 0, "k_rows": 0} for p in ("collect", "advantages", "update")}

    def _on_forward(self, module, args, output):
        phase = self.trainer.phase if self.trainer is not None else None
        if phase not in self.work or not isinstance(module, self._net_cls) or len(args) < 2:
            return
        obs, intr = args[0], args[1]
        rows, k = obs.reshape(-1, obs.shape[-1]).shape[0], max(intr.shape[-2], 1)
        w = self.work[phase]
        w["flops"] += rows * d2mav_a_flops(self.model, k) * (3 if torch.is_grad_enabled() else 1)
        w["rows"] += rows
        w["k_rows"] += rows * k

    def __enter__(self):
        self.hook = torch.nn.modules.module.register_module_forward_hook(self._on_forward)
        return self

    def __exit__(self, *exc):
        self.hook.remove()

    def on_phase_start(self, trainer, phase):
        self.trainer = trainer
        synchronize(trainer.device)  # on a GPU, each phase's time is its own work, not the queue of the one before
        self.t0[phase] = time.perf_counter()

    def on_phase_end(self, trainer, phase, value):
        synchronize(trainer.device)
        dt = time.perf_counter() - self.t0[phase]
        if phase == "collect":
            batch = value
            done = batch.get(("next", "done")).squeeze(-1)
            mask = batch.get(("agents", "mask"))
            real_k = batch.get(("agents", "intruder_mask")).sum(-1)[mask]
            self.iters.append({
                "collect_s": dt,
                "frames": batch.numel(),
                "k_cap": batch.get(("agents", "intruder_mask")).shape[-1],
                "agent_steps": int(mask.sum()),
                "episodes": int(done.sum()),
                "episode_steps": batch.get(("next", "stats", "steps"))[done].tolist(),
                "real_k_mean": float(real_k.float().mean()) if real_k.numel() else 0.0,
                "real_k_max": int(real_k.max()) if real_k.numel() else 0,
            })
        elif phase == "advantages":
            self.iters[-1]["gae_s"] = dt
        elif phase == "update":
            self.iters[-1].update(update_s=dt, work=self.work)
            self.work = self._fresh()


def compose(overrides: list[str]) -> dict:
    from hydra import compose as hcompose
    from hydra import initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = hcompose("config", overrides=overrides)
    return OmegaConf.to_container(cfg, resolve=True)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=10, help="PPO iterations in all (default 10)")
    p.add_argument("--warmup", type=int, default=4,
                   help="first iterations left out of the rates (default 4: the simulator compiles its reset "
                        "graphs as episodes first end, in the first iterations)")
    p.add_argument("--bf16", choices=("auto", "true", "false"), default=None,
                   help="bfloat16 autocast in the update (algo.bf16; default: the config's); auto: where the "
                        "CPU has native bf16")
    p.add_argument("--workers", type=int, default=0, help="collector worker processes (0 = in-process)")
    p.add_argument("--threads", type=int, default=None, help="learner torch threads (default: the config's)")
    p.add_argument("--out", default="runs/benchmark_train")
    p.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. +case=B model.hidden_dim=64")
    a = p.parse_args()
    log = setup_logging()
    if a.iterations <= a.warmup:
        p.error(f"--iterations ({a.iterations}) must exceed --warmup ({a.warmup})")

    from atc_torchrl.config import to_train_config
    from atc_torchrl.errors import ConfigError
    from atc_torchrl.training.trainer import train

    overrides = [
        f"train.iterations={a.iterations}", "train.episodes=null", "train.minutes=null",
        f"collector.workers={a.workers}", "logger.wandb.enabled=false",
        "checkpoint.every=0", "convergence.stop=false", "train.eval_episodes=0", "checkpoint.select_episodes=0",
        *([f"threads={a.threads}"] if a.threads else []), *([f"algo.bf16={a.bf16}"] if a.bf16 else []),
        *a.overrides,
    ]
    try:
        cfg = compose(overrides)
        to_train_config(cfg)  # every bad value before any work
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except Exception as exc:  # hydra's override / missing-key errors
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    load0 = loadavg()
    torch.set_num_threads(int(cfg["threads"]))
    from atc_torchrl.config import require_device

    try:
        device = require_device(cfg["device"])
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"{torch.get_num_threads()} threads"
    log.info("matmul rate, %s (torch.mm, best of 5) ...", where)
    peak = {"fp32": matmul_rate(torch.float32, device=device)}
    bf16 = use_bf16(cfg["algo"]["bf16"], device.type)
    if device.type == "cuda" or native_bf16() or bf16:
        peak["bf16"] = matmul_rate(torch.bfloat16, device=device)
        log.info("  fp32 %.1f GFLOP/s, bf16 %.1f GFLOP/s", peak["fp32"], peak["bf16"])
    else:  # emulated bf16 is far slower than fp32: timing it would take minutes and say nothing useful
        log.info("  fp32 %.1f GFLOP/s; this CPU has no native bf16 (no AMX / AVX512-BF16): bf16 not timed",
                 peak["fp32"])

    log.info("training %d iterations (%d warm-up): case %s, model %s, %d workers, bf16 %s",
             a.iterations, a.warmup, cfg["env"]["case"], cfg["model"]["name"], a.workers, bf16)
    t0 = time.perf_counter()
    try:
        with Probe(cfg["model"]) as probe:
            summary = train(cfg, a.out, hooks=[probe])
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    total_s = time.perf_counter() - t0

    its = probe.iters[a.warmup:]
    if not its:
        print("error: no measured iteration ran", file=sys.stderr)
        sys.exit(1)
    model = cfg["model"]
    flops_ok = model["name"] == "d2mav_a"
    sums = {k: sum(it[k] for it in its) for k in ("collect_s", "gae_s", "update_s", "frames", "agent_steps", "episodes")}
    wall = sums["collect_s"] + sums["gae_s"] + sums["update_s"]
    ep_steps = [s for it in probe.iters for s in it["episode_steps"]]
    mean_ep_steps = statistics.fmean(ep_steps) if ep_steps else None
    result = {
        "case": cfg["env"]["case"], "model": model["name"], "enc_dim": model.get("enc_dim"),
        "hidden_dim": model.get("hidden_dim"), "aircraft": cfg["env"]["aircraft"], "workers": a.workers,
        "parallel_episodes": cfg["collector"]["parallel_episodes"], "steps": cfg["collector"]["steps"],
        "epochs": cfg["algo"]["epochs"], "minibatch_size": cfg["algo"]["minibatch_size"], "bf16": bf16,
        "threads": int(cfg["threads"]), "device": str(device), "iterations": len(probe.iters), "measured_iterations": len(its),
        "agent_steps_per_s": round(sums["agent_steps"] / wall),
        # episode-equivalents: env steps per second over the mean episode length (as the training loop logs)
        "episodes_per_s": round(sums["frames"] / wall / mean_ep_steps, 3) if mean_ep_steps else None,
        "episodes_finished_per_s": round(sums["episodes"] / wall, 3),
        "mean_episode_steps": round(mean_ep_steps, 1) if mean_ep_steps else None,
        "iteration_s": round(wall / len(its), 3),
        "collect_s": round(sums["collect_s"] / len(its), 3),
        "gae_s": round(sums["gae_s"] / len(its), 3),
        "update_s": round(sums["update_s"] / len(its), 3),
        "collect_fraction": round(sums["collect_s"] / wall, 3),
        "update_fraction": round(sums["update_s"] / wall, 3),
        "collect_agent_steps_per_s": round(sums["agent_steps"] / sums["collect_s"]),
        "update_agent_steps_per_s": round(sums["agent_steps"] * cfg["algo"]["epochs"] / sums["update_s"]),
        "agent_steps_per_iteration": round(sums["agent_steps"] / len(its)),
        "real_intruders_mean": round(statistics.fmean(it["real_k_mean"] for it in its), 2),
        "real_intruders_max": max(it["real_k_max"] for it in its),
        "k_cap": its[0]["k_cap"],
        "matmul_gflops": {k: round(v, 1) for k, v in peak.items()},
        "loadavg_start": load0, "loadavg_end": loadavg(),
        "total_s": round(total_s, 1), "train_result": summary, "out": a.out,
    }
    if flops_ok:
        def phase(name):
            return {k: sum(it["work"][name][k] for it in its) for k in ("flops", "rows", "k_rows")}

        col, gae, upd = phase("collect"), phase("advantages"), phase("update")
        collect_estimated = col["rows"] == 0  # worker processes: their network calls are not seen here
        if collect_estimated:
            col = {"flops": sum(it["agent_steps"] * d2mav_a_flops(model, max(it["real_k_max"], 1)) for it in its),
                   "rows": sums["agent_steps"], "k_rows": 0}
        collect_f, gae_f, update_f = col["flops"], gae["flops"], upd["flops"]
        k_upd = upd["k_rows"] / upd["rows"] if upd["rows"] else 1.0
        rate = lambda f, s: f / s / 1e9  # noqa: E731
        result.update({
            "flops_per_agent_step_forward": round(d2mav_a_flops(model, k_upd)),
            "flops_per_agent_step_forward_kcap": round(d2mav_a_flops(model, its[0]["k_cap"])),
            "update_k_mean": round(k_upd, 2),
            "collect_rows_per_agent_step": round(col["rows"] / sums["agent_steps"], 3),
            "collect_k_mean": round(col["k_rows"] / col["rows"], 2) if col["k_rows"] else None,
            "collect_flops_estimated": collect_estimated,
            "flops_per_agent_step_total": round((collect_f + gae_f + update_f) / sums["agent_steps"]),
            "gflops_per_iteration": {"collect": round(collect_f / len(its) / 1e9, 2),
                                     "gae": round(gae_f / len(its) / 1e9, 2),
                                     "update": round(update_f / len(its) / 1e9, 2)},
            "achieved_gflops": {"loop": round(rate(collect_f + gae_f + update_f, wall), 2),
                                "collect": round(rate(collect_f, sums["collect_s"]), 2),
                                "update": round(rate(update_f, sums["update_s"]), 2)},
            "fraction_of_matmul": {"loop_vs_fp32": round(rate(collect_f + gae_f + update_f, wall) / peak["fp32"], 4),
                                   "collect_vs_fp32": round(rate(collect_f, sums["collect_s"]) / peak["fp32"], 4),
                                   "update_vs_fp32": round(rate(update_f, sums["update_s"]) / peak["fp32"], 4),
                                   **({"update_vs_bf16": round(rate(update_f, sums["update_s"]) / peak["bf16"], 4)}
                                      if bf16 else {})},
        })
    else:
        log.info("FLOP count is implemented for d2mav_a only: skipped for %s", model["name"])
    table(result)
    emit_result(result, a.out)


def table(r: dict):
    lines = [
        f"PPO loop, case {r['case']}, {r['model']} ({r['enc_dim']}/{r['hidden_dim']}), {r['workers']} workers, "
        f"{r['parallel_episodes']} x {r['steps']} steps/iteration, {r['epochs']} epochs, bf16 {r['bf16']}, "
        f"{r['threads']} threads, load {r['loadavg_start']} -> {r['loadavg_end']}",
        f"  {r['agent_steps_per_s']:>9} agent-steps/s   {r['episodes_per_s']} episodes/s "
        f"({r['episodes_finished_per_s']} finished/s, mean episode {r['mean_episode_steps']} steps)",
        f"  iteration {r['iteration_s']:.2f} s = collect {r['collect_s']:.2f} s ({100 * r['collect_fraction']:.0f}%)"
        f" + GAE {r['gae_s']:.2f} s + update {r['update_s']:.2f} s ({100 * r['update_fraction']:.0f}%)",
        f"  collect {r['collect_agent_steps_per_s']} agent-steps/s; update {r['update_agent_steps_per_s']} "
        f"agent-step-epochs/s; real intruders mean {r['real_intruders_mean']} max {r['real_intruders_max']} "
        f"(K cap {r['k_cap']})",
        f"  matmul ({r['device']}): fp32 {r['matmul_gflops']['fp32']} GFLOP/s, bf16 "
        f"{r['matmul_gflops'].get('bf16', 'not timed (no native bf16)')} GFLOP/s",
    ]
    if "achieved_gflops" in r:
        g, f = r["achieved_gflops"], r["fraction_of_matmul"]
        lines += [
            f"  network FLOPs/agent-step forward: {r['flops_per_agent_step_forward']} at the update's mean K "
            f"{r['update_k_mean']} ({r['flops_per_agent_step_forward_kcap']} at K cap); collection runs "
            f"{r['collect_rows_per_agent_step']} rows/agent-step at K {r['collect_k_mean']}"
            f"{' (estimated: workers)' if r['collect_flops_estimated'] else ''}; all work per agent-step "
            f"{r['flops_per_agent_step_total']}",
            f"  achieved: loop {g['loop']} GFLOP/s, collect {g['collect']}, update {g['update']}; fraction of "
            + ", ".join(f"{k} {100 * v:.2f}%" for k, v in f.items()),
        ]
    sys.stderr.write("\n".join(lines) + "\n")
    sys.stderr.flush()


if __name__ == "__main__":
    main()
