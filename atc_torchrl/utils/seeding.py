"""Independent seed streams from one seed: hash (seed, stream name) rather than seed + k, which would make
seed 0's worker 1 replay seed 1's worker 0."""

from __future__ import annotations

import zlib

import numpy as np


def derive_seed(seed: int, stream: str) -> int:
    ss = np.random.SeedSequence([int(seed), zlib.crc32(stream.encode())])
    return int(ss.generate_state(1, dtype=np.uint32)[0])
