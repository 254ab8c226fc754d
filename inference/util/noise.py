"""Keyed random numbers: every pedestrian-window draws from its own rows of a seeded noise bank.

Results must not depend on batch size, chunking or order, yet drawing
per-window generators would need a Python loop over windows. Instead one bank
of iid standard normals and uniforms is drawn from the seed, and window ``b``
with key ``key_b`` (a hash of clip, start frame and agent) uses the K
consecutive bank rows starting at ``key_b mod M``. Within a window the K
samples use distinct rows, so they are independent; different windows may
share rows, which leaves every window's draws exactly distributed (only
across-window Monte Carlo errors are correlated, as with common random
numbers).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pandas as pd
import torch
from torch import Tensor

BANK_ROWS = 1 << 14


def window_keys(index: pd.DataFrame) -> Tensor:
    """A stable 31-bit key per pedestrian-window from (clip, start_frame, agent_id): [B] int64."""
    clip_hash = np.array([zlib.crc32(str(c).encode()) for c in index["clip"].unique()], dtype=np.int64)
    clip_code = pd.Categorical(index["clip"], categories=index["clip"].unique()).codes
    h = clip_hash[clip_code] * 1_000_003 + index["start_frame"].to_numpy(np.int64) * 7_919 + \
        index["agent_id"].to_numpy(np.int64) * 104_729
    h = (h ^ (h >> 16)) * 0x45D9F3B
    return torch.from_numpy((h ^ (h >> 16)) & 0x7FFFFFFF)


@dataclass(frozen=True)
class NoiseBank:
    """``normal`` [M, T, D] standard normals and ``uniform`` [M, T, D] uniforms, drawn from ``seed``."""
    normal: Tensor
    uniform: Tensor

    @classmethod
    @lru_cache(maxsize=8)
    def create(cls, seed: int, steps: int, dims: int, rows: int = BANK_ROWS, dtype=torch.float64) -> "NoiseBank":
        """The bank of ``seed`` (once per process and arguments: a pure function of them, read-only)."""
        g = torch.Generator().manual_seed(int(seed))
        return cls(torch.randn(rows, steps, dims, generator=g, dtype=dtype),
                   torch.rand(rows, steps, dims, generator=g, dtype=dtype))

    def rows(self, keys: Tensor, n_samples: int) -> Tensor:
        """Bank rows of each window's samples: [B, K] long."""
        if n_samples > self.normal.shape[0]:
            raise ValueError(f"at most {self.normal.shape[0]} samples per window")
        return (keys[:, None] + torch.arange(n_samples)) % self.normal.shape[0]

    def draw(self, keys: Tensor, n_samples: int) -> tuple[Tensor, Tensor]:
        """(normals, uniforms) for each window and sample: [B, K, T, D] each."""
        r = self.rows(keys, n_samples)
        return self.normal[r], self.uniform[r]
