import torch

from atc_torchrl.evaluation.plots import learning_curve, rolling


def test_rolling_mean_matches_a_direct_computation():
    x = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    torch.testing.assert_close(rolling(x, 2), torch.tensor([1.0, 1.5, 2.5, 3.5, 4.5], dtype=torch.float64))


def test_learning_curve_writes_a_png(tmp_path):
    out = learning_curve([10, 20, 30, 30], aircraft=30, out=tmp_path / "c.png", window=2, converged_at=4)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
