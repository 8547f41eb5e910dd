"""The GPU path (device=cuda). On any machine: its sync-free collection (env.sync_free and the policy's
sync-free pass, which a CUDA device turns on) reads nothing on the host per step and plays the same
trajectories as the compacted CPU path, and the device settings fail with one clear error. Where a CUDA
device is present: collection under CUDA's sync debug mode, training, evaluation and checkpoints on it
(skipped otherwise, with the reason; scripts/gpu_check.sh runs them with the GPU benchmarks)."""

import collections
import traceback
from pathlib import Path

import pytest
import torch
from torch.overrides import TorchFunctionMode

from atc_torchrl.config import require_device, to_train_config
from atc_torchrl.envs import make_env
from atc_torchrl.errors import ConfigError
from atc_torchrl.evaluation.rollout import LogitsPolicy
from atc_torchrl.models import make_actor_critic
from atc_torchrl.models.policy import ActiveSlotsNet
from atc_torchrl.training.collect import make_collector

ROOT = Path(__file__).resolve().parents[1]
CROSS = dict(case=str(ROOT / "tests" / "data" / "cross.yaml"), aircraft=4, compile=False)  # episodes of ~100 steps
CUDA = pytest.mark.skipif(not torch.cuda.is_available(),
                          reason="no CUDA device: the GPU path's tests run where one is (scripts/gpu_check.sh)")

# What reads a tensor's value on the host: on a GPU each is a device-to-host round trip that stalls the queue.
HOST_READS = {torch.Tensor.item, torch.Tensor.__bool__, torch.Tensor.tolist, torch.Tensor.__int__,
              torch.Tensor.__float__, torch.Tensor.__index__, torch.nonzero, torch.Tensor.nonzero,
              torch.Tensor.numpy, torch.Tensor.cpu, torch.unique_consecutive}


class HostReads(TorchFunctionMode):
    """Counts host reads of tensor values by where they are made (CPU tensors too: the same code on a GPU)."""

    def __init__(self):
        super().__init__()
        self.where = collections.Counter()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func in HOST_READS:
            frame = [f for f in traceback.extract_stack()[:-1] if "site-packages/torch/" not in f.filename][-1]
            self.where[f"{func.__name__} at {Path(frame.filename).name}:{frame.lineno}"] += 1
        return func(*args, **(kwargs or {}))


def _collect_counting(sync_free: bool):
    """Host reads while collecting a batch of 8 episode streams x 60 steps in which episodes end and restart."""
    actor, _ = make_actor_critic("d2mav_a", enc_dim=16, hidden_dim=32)
    actor.module[0].module.sync_free = sync_free  # as a CUDA input would set it
    collector, _ = make_collector({**CROSS, "sync_free": sync_free}, actor, 0, 8, 60, seed=0)
    batches = iter(collector)
    next(batches), next(batches)  # episodes of the first draw end around step 100
    with HostReads() as reads:
        batch = next(batches)
    collector.shutdown()
    return reads.where, int(batch.get(("next", "done")).sum())


def test_sync_free_collection_reads_nothing_on_the_host():
    reads, ended = _collect_counting(sync_free=True)
    assert ended > 0, "the counted batch must restart episodes"
    assert not reads, f"host reads per batch: {dict(reads)}"
    compacted, _ = _collect_counting(sync_free=False)  # the counter sees the CPU path's reads
    assert sum(compacted.values()) >= 60, dict(compacted)


def _pair(**kw):
    return (make_env(num_envs=8, seed=3, **{**CROSS, **kw}, sync_free=True),
            make_env(num_envs=8, seed=3, **{**CROSS, **kw}, sync_free=False))


KEYS = [("agents", k) for k in ("observation", "intruders", "intruder_mask", "mask", "done")] + ["done"]


def _assert_same(a, b, rows=slice(None), keys=KEYS):
    for key in keys:
        torch.testing.assert_close(a.get(key)[rows], b.get(key)[rows], msg=lambda m: f"{key}: {m}")


def test_sync_free_env_plays_the_same_episodes_as_the_compacted_path():
    """Same steps until episodes end; then the others go on unchanged, and each restarted one is observed
    as the compacted path observes that state."""
    free, ref = _pair()
    policy = LogitsPolicy(make_actor_critic("d2mav_a", enc_dim=16, hidden_dim=32)[0].module[0].module.net)
    td_f, td_r = free.reset(), ref.reset()
    _assert_same(td_f, td_r)
    for _ in range(400):
        out_f, nxt_f = free.step_and_maybe_reset(policy(td_f))
        td_r.set(("agents", "action"), td_f.get(("agents", "action")))
        out_r, nxt_r = ref.step_and_maybe_reset(td_r)
        _assert_same(out_f["next"], out_r["next"], keys=KEYS + [("agents", "reward")])
        ended = out_f["next", "done"].reshape(-1)
        if ended.any():
            break
        td_f, td_r = nxt_f, nxt_r
    assert ended.any() and not ended.all(), "some episodes, not all, must end within 400 steps"
    _assert_same(nxt_f, nxt_r, rows=~ended)  # the others go on as they were
    assert (free.state["t"][ended] == 0).all() and (free.state["entered"][ended] == (free.state["arrival"][ended] == 0)).all()
    check = make_env(num_envs=8, seed=3, **CROSS, sync_free=False)
    check.load_state_dict(free.state_dict())
    _assert_same(nxt_f, check.observe(), keys=KEYS[:4])  # the restarted episodes observed as the CPU path would


def test_sync_free_env_meets_its_specs():
    from torchrl.envs.utils import check_env_specs

    check_env_specs(make_env(num_envs=4, seed=0, **CROSS, sync_free=True), seed=0)


def test_sync_free_policy_pass_matches_the_compacted_one():
    env = make_env(num_envs=8, seed=1, **CROSS)
    td = env.reset()
    for _ in range(30):
        td.set(("agents", "action"), torch.ones(8, 4, dtype=torch.long))
        td = env.step_and_maybe_reset(td)[1]
    net = make_actor_critic("d2mav_a", enc_dim=16, hidden_dim=32)[0].module[0].module.net
    args = [td.get(("agents", k)) for k in ("observation", "intruders", "intruder_mask", "mask")]
    (lf, vf), (lc, vc) = ActiveSlotsNet(net, sync_free=True)(*args), ActiveSlotsNet(net, sync_free=False)(*args)
    assert args[3].any() and not args[3].all()
    torch.testing.assert_close(lf, lc, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(vf, vc, atol=1e-5, rtol=1e-5)


def test_the_lstm_baselines_gpu_pass_matches_the_packed_one():
    """D2MAV on a GPU reads its LSTM state at each row's length instead of packing (no host read)."""
    from atc_torchrl.models.baselines import lstm_final_state

    torch.manual_seed(0)
    lstm = torch.nn.LSTM(16, 8, batch_first=True)
    h, lengths = torch.randn(64, 6, 16), torch.randint(0, 7, (64,))
    lengths[0] = 0
    packed, gathered = lstm_final_state(lstm, h, lengths), lstm_final_state(lstm, h, lengths, packed=False)
    torch.testing.assert_close(gathered, packed)
    assert (packed[0] == 0).all()


def test_training_runs_on_the_sync_free_env(tmp_path):
    """The trainer's side of the GPU path (GAE, the update, resets inside batches) on the CPU."""
    from atc_torchrl.training.trainer import train
    from tests.test_training import CROSS as CROSS_OVERRIDES, config

    result = train(config(*CROSS_OVERRIDES, "env.sync_free=true", "train.iterations=5"), tmp_path)
    assert result["iterations"] == 5 and result["episodes"] > 0  # episodes ended and restarted by mask


def test_device_settings_fail_with_one_clear_error():
    with pytest.raises(ConfigError, match="use cpu, cuda or cuda:N"):
        to_train_config({"device": "gpu"})
    with pytest.raises(ConfigError, match="collector.workers=0"):
        to_train_config({"device": "cuda", "collector": {"workers": 2}})
    with pytest.raises(ConfigError, match="runs on the CPU"):
        to_train_config({"device": "cuda", "env": {"simulator": "bluesky"}, "collector": {"parallel_episodes": 1}})
    with pytest.raises(ConfigError, match="env.sync_free"):
        make_env(sync_free="yes")
    assert to_train_config({"device": "cuda:1"}).device == "cuda:1"  # a GPU run's config loads anywhere
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA device"):
            require_device("cuda")


def test_bluesky_is_refused_by_the_sync_free_env():
    pytest.importorskip("bluesky")
    with pytest.raises(ConfigError, match="env.simulator=vector"):
        make_env(simulator="bluesky", sync_free=True)


# ----- where a CUDA device is present ------------------------------------------------------------------------
@CUDA
@pytest.mark.parametrize("model, compile_", [("d2mav_a", False), ("d2mav_a", True), ("d2mav", False), ("d2ma", False)])
def test_cuda_collection_never_synchronises(model, compile_):
    actor, _ = make_actor_critic(model, enc_dim=16, hidden_dim=32)
    actor.to("cuda")
    collector, env = make_collector({**CROSS, "compile": compile_}, actor, 0, 64, 60, seed=0, device="cuda")
    assert env.sync_free
    batches = iter(collector)
    next(batches), next(batches)  # compiles; episodes end in the next batch
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        batch = next(batches)
    finally:
        torch.cuda.set_sync_debug_mode("default")
        collector.shutdown()
    assert batch.device.type == "cuda" and int(batch.get(("next", "done")).sum()) > 0


@CUDA
def test_cuda_env_matches_the_cpu_one():
    gpu = make_env(num_envs=8, seed=3, device="cuda", **CROSS)
    cpu = make_env(num_envs=8, seed=3, **CROSS, sync_free=True)
    td_g, td_c = gpu.reset(), cpu.reset()
    for _ in range(50):
        action = torch.randint(0, 3, (8, 4))
        td_g.set(("agents", "action"), action.cuda())
        td_c.set(("agents", "action"), action)
        out_g, td_g = gpu.step_and_maybe_reset(td_g)
        out_c, td_c = cpu.step_and_maybe_reset(td_c)
        for key in KEYS + [("agents", "reward")]:
            torch.testing.assert_close(out_g["next"].get(key).cpu(), out_c["next"].get(key), atol=1e-4, rtol=1e-4)


@CUDA
def test_cuda_training_end_to_end_and_its_checkpoint_on_the_cpu(tmp_path):
    from atc_torchrl.checkpoint import load_checkpoint
    from atc_torchrl.commands.evaluate import main as evaluate_main
    from atc_torchrl.training.trainer import train
    from tests.test_training import CROSS as CROSS_OVERRIDES, config

    cfg = config(*CROSS_OVERRIDES, "device=cuda", "collector.parallel_episodes=64", "train.iterations=3",
                 "train.eval_episodes=4", "checkpoint.select_episodes=4", "checkpoint.select_every=8",
                 "convergence.window=8")
    result = train(cfg, tmp_path)
    assert result["iterations"] == 3 and "score_mean" in result["eval"]["greedy"]
    ck = load_checkpoint(tmp_path / "checkpoints" / "last.pt")  # map_location cpu
    assert all(v.device.type == "cpu" for v in ck["loss"].values()) and "cuda" in ck["rng"]
    train({**cfg, "train": {**cfg["train"], "iterations": 4}, "resume": str(tmp_path / "checkpoints" / "last.pt")},
          tmp_path / "resumed")
    assert evaluate_main([f"checkpoint={tmp_path / 'checkpoints' / 'last.pt'}", "episodes=4", "num_envs=4", "device=cpu",
                   f"out={tmp_path / 'eval'}", "progress=false"]) == 0
