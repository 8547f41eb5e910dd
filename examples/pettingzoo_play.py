"""Play a shipped policy through the PettingZoo view of the environment (atc_torchrl.interop) and print its
scores: the loop any PettingZoo user writes, with the trained network (or its ONNX export) as the policy.

    python examples/pettingzoo_play.py policies/d2mav_a_case_A_seed0.pt --episodes 5
    python examples/pettingzoo_play.py policies/d2mav_a_case_B_seed1.pt --case B --aircraft 60 --check
    python examples/pettingzoo_play.py policies/d2mav_a_case_A_seed0.pt --onnx policy.onnx   # the exported file

The environment is the checkpoint's (its env config, with --case / --aircraft on top), and the episodes are
those of `python -m atc_torchrl evaluate checkpoint=... mode=greedy num_envs=1 seed=S` (the env seed
derive_seed(S, "eval"); S defaults to the checkpoint's seed), so the scores are the same: --check plays them
with our own rollout too (evaluation.rollout.play, LogitsPolicy greedy) and says whether every episode's
statistics are equal.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing too


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="a checkpoint or shipped policy file (policies/*.pt)")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--case", default=None, help="default: the checkpoint's")
    p.add_argument("--aircraft", type=int, default=None, help="default: the checkpoint's")
    p.add_argument("--seed", type=int, default=None, help="the run seed (default: the checkpoint's)")
    p.add_argument("--onnx", default=None, help="play this ONNX export of the checkpoint instead (onnxruntime)")
    p.add_argument("--check", action="store_true", help="also play the episodes with our own rollout; compare")
    a = p.parse_args(argv)
    import torch

    from atc_torchrl.interop.pettingzoo_env import ATCParallelEnv, play_episodes
    from atc_torchrl.interop.policy import TorchPolicy, load_network
    from atc_torchrl.utils.seeding import derive_seed

    torch.set_num_threads(1)
    net, train_cfg = load_network(a.checkpoint)
    env_cfg = asdict(train_cfg.env)
    env_cfg.update({k: v for k, v in (("case", a.case), ("aircraft", a.aircraft)) if v is not None})
    seed = train_cfg.seed if a.seed is None else a.seed
    env_seed = derive_seed(seed, "eval")  # the evaluate command's episode stream
    if a.onnx:
        from atc_torchrl.interop.onnx_policy import OnnxPolicy

        policy = OnnxPolicy(a.onnx)
    else:
        policy = TorchPolicy(net)
    env = ATCParallelEnv(seed=env_seed, **env_cfg)
    stats = play_episodes(env, policy, a.episodes, seed=env_seed)
    scores = [s["score"] for s in stats]
    result = {"checkpoint": a.checkpoint, "policy": "onnx" if a.onnx else "torch", "case": env_cfg["case"],
              "aircraft": env_cfg["aircraft"], "seed": seed, "env_seed": env_seed, "scores": scores,
              "score_mean": statistics.mean(scores),
              "same_episodes_as": f"python -m atc_torchrl evaluate checkpoint={a.checkpoint} mode=greedy num_envs=1 "
                                  f"episodes={a.episodes} seed={seed} case={env_cfg['case']} "
                                  f"aircraft={env_cfg['aircraft']}"}
    if a.check:
        from atc_torchrl import make_env
        from atc_torchrl.evaluation.rollout import LogitsPolicy, play

        raw = play(make_env(num_envs=1, seed=env_seed, **env_cfg), LogitsPolicy(net, greedy=True), a.episodes,
                   progress=False)
        ours = [{k: raw[k][i] for k in stats[0]} for i in range(a.episodes)]
        result.update(rollout_scores=raw["score"], equal=ours == stats)
    print(f"{len(scores)} episodes, case {env_cfg['case']}, {env_cfg['aircraft']} aircraft: scores {scores}, "
          f"mean {result['score_mean']:.2f}" + (f"; our rollout {raw['score']}: every statistic "
                                                f"{'equal' if result['equal'] else 'DIFFERENT'}" if a.check else ""),
          file=sys.stderr)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
