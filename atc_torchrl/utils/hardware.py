"""What this CPU can do, for choices that depend on it (bf16 in the update)."""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path


@functools.cache
def native_bf16() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AMX or AVX512-BF16); elsewhere torch emulates it at a
    few GFLOP/s, far slower than fp32."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def synchronize(device) -> None:
    """Wait for the device's queued work (a GPU runs its kernels after the call that queued them returns):
    before reading a clock in a benchmark. Nothing to wait for on the CPU."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def use_bf16(setting, device_type: str = "cpu") -> bool:
    """algo.bf16: true / false, or "auto" = where the device has native bf16 (this CPU, or a CUDA GPU that
    supports it)."""
    if setting != "auto":
        return bool(setting)
    if device_type == "cuda":
        import torch

        return torch.cuda.is_bf16_supported()
    return native_bf16()


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op threads set to n inside the block, put back after it."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
