"""The policy outside Python training code (atc_torchrl/interop/onnx_export.py, onnx_policy.py): exported to
ONNX and TorchScript, it gives the torch policy's greedy actions on recorded observations of real episodes
(every aircraft count and intruder width they hold), plays our own rollout to the same episodes, and the
export command's one-line errors."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from atc_torchrl.envs import EnvConfig  # noqa: E402
from atc_torchrl.errors import ConfigError  # noqa: E402
from atc_torchrl.interop.onnx_export import (  # noqa: E402
    export_onnx, export_torchscript, metadata, recorded_observations,
)
from atc_torchrl.interop.onnx_policy import OnnxPolicy  # noqa: E402
from atc_torchrl.interop.policy import TensorDictPolicy, TorchPolicy, TorchScriptPolicy, load_network  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "d2mav_a_case_A_seed0.pt"
# dense traffic: up to ~20 aircraft at once, most with several intruders
DENSE = EnvConfig(case="C", aircraft=20, arrival_min_s=60.0, arrival_max_s=120.0)


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    net, cfg = load_network(SHIPPED)
    path = export_onnx(net, tmp_path_factory.mktemp("onnx") / "policy.onnx", meta=metadata(net, SHIPPED, cfg))
    return net, cfg, OnnxPolicy(path)


@pytest.fixture(scope="module")
def recorded(shipped):
    return recorded_observations(shipped[0], DENSE, steps=100, seed=1)


def test_onnx_gives_the_torch_policys_actions_on_recorded_observations(shipped, recorded):
    net, _, onnx_policy = shipped
    torch_policy = TorchPolicy(net)
    shapes = {(o.shape[0], int(m.any(0).sum())) for o, _, m in recorded}
    assert len(shapes) > 15 and max(n for n, _ in shapes) >= 10  # many aircraft counts and intruder widths
    for inputs in recorded:
        assert np.array_equal(onnx_policy(*inputs), torch_policy(*inputs))
        # float32 GEMMs in another order: |logits| reach ~20 here, so the gap is relative (~1e-6)
        np.testing.assert_allclose(onnx_policy.logits(*inputs), torch_policy.logits(*inputs), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", ["d2ma_time", "d2mav"])
def test_the_baselines_export_exactly_too(name, tmp_path):
    """D2MA's ranking (a stable argsort in torch) and D2MAV's LSTM (packed sequences) are swapped for exact
    equivalents while exporting: the same actions, TorchScript's logits bit for bit."""
    from atc_torchrl.models import make_net

    torch.manual_seed(0)
    net = make_net(name, enc_dim=16, hidden_dim=32, **({"lstm_dim": 16} if name == "d2mav" else {})).eval()
    steps = recorded_observations(net, EnvConfig(case="C", aircraft=10, arrival_min_s=60.0, arrival_max_s=120.0), 30)
    with torch.no_grad():  # centre the head on real logits: a fresh net would advise 0 everywhere
        net.head.bias[:3] -= net(*(torch.as_tensor(x) for x in steps[-1]))[0].mean(0)
    ts = TorchScriptPolicy(export_torchscript(net, tmp_path / "p.ts"))
    onnx_policy, ref = OnnxPolicy(export_onnx(net, tmp_path / "p.onnx")), TorchPolicy(net)
    for inputs in steps[::2]:
        assert np.array_equal(ts.logits(*inputs), ref.logits(*inputs))
        assert np.array_equal(onnx_policy(*inputs), ref(*inputs))
        np.testing.assert_allclose(onnx_policy.logits(*inputs), ref.logits(*inputs), rtol=1e-5, atol=1e-5)


def test_onnx_policy_plays_our_rollout_to_the_same_episodes(shipped):
    from atc_torchrl import make_env
    from atc_torchrl.evaluation.rollout import LogitsPolicy, play

    net, cfg, onnx_policy = shipped
    env = dict(case="B", aircraft=3)
    ours = play(make_env(num_envs=2, seed=3, **env), LogitsPolicy(net), 2, progress=False)
    exported = play(make_env(num_envs=2, seed=3, **env), TensorDictPolicy(onnx_policy), 2, progress=False)
    assert all(ours[k] == exported[k] for k in ("score", "speed_changes", "tas_change_dkt", "steps", "actions"))


def test_onnx_policy_checks_its_inputs(shipped, tmp_path):
    onnx_policy = shipped[2]
    assert onnx_policy(np.zeros((0, 5)), np.zeros((0, 20, 7)), np.zeros((0, 20), bool)).shape == (0,)
    one = onnx_policy(np.zeros((1, 5)), np.zeros((1, 0, 7)), np.zeros((1, 0), bool))  # no intruder column at all
    assert one.shape == (1,) and onnx_policy.metadata["env"]["case"] == "A"
    with pytest.raises(ConfigError, match="reads 5 ownship and 7 intruder features, got 6"):
        onnx_policy(np.zeros((2, 6)), np.zeros((2, 3, 7)), np.ones((2, 3), bool))
    with pytest.raises(ConfigError, match="no such file"):
        OnnxPolicy(tmp_path / "none.onnx")
    (tmp_path / "bad.onnx").write_bytes(b"not onnx")
    with pytest.raises(ConfigError, match="cannot be loaded"):
        OnnxPolicy(tmp_path / "bad.onnx")


def test_export_command_writes_a_checked_file_and_fails_in_one_line(tmp_path, capsys):
    from atc_torchrl.commands.export import main

    out = tmp_path / "policy.onnx"
    assert main([f"checkpoint={SHIPPED}", f"out={out}", "check_steps=20"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["check"]["actions_equal"] and result["check"]["rows"] >= 20 and out.is_file()
    assert OnnxPolicy(out).metadata["model"] == "d2mav_a"
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    for args, message in ((["checkpoint=/nonexistent.pt"], "no such file"), ([f"checkpoint={tmp_path / 'bad.pt'}"],
                          "cannot be read"), ([f"checkpoint={SHIPPED}", "out=p.txt"], "end it in .onnx"),
                          (["out=p.onnx"], "give checkpoint=PATH")):
        assert main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("error: ") and message in err[-1], err
