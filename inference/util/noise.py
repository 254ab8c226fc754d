"""Keyed random numbers: every pedestrian-window draws from its own rows of a seeded noise bank.

Results must not depend on batch size, chunking or order, yet drawing
per-window generators would need a Python loop over windows. Instead one bank
of iid standard normals and uniforms is drawn from the seed, and window ``b``
with key ``key_b`` (a hash of clip, start frame and agent) uses the K
consecutive bank rows starting at ``key_b mod M``. Within a window the K
samples use distinct rows, so they are independent (unless the bank is
antithetic, below); different windows may
share rows, which leaves every window's draws exactly distributed (only
across-window Monte Carlo errors are correlated, as with common random
numbers).

An *antithetic* bank balances its normals in aligned blocks of 4 rows: at
every step the block's rows form two pairs (z, -z), and the pairing changes
with the step ((01)(23), (02)(13), (03)(12), then again), so the block's
normals sum to zero at every step while no two of its rows are mirror images
over a whole path. A window's rows start at a multiple of 4, so its K samples
are K / 4 such blocks. Every sample is still an exact draw (each row's normals
are iid standard normals: a negated standard normal is one); what changes is
the Monte Carlo error of the window's averages. A weighted mean of K samples of
a Gaussian random walk carries the walk's spread / sqrt(K) as noise, which the
blocks cancel wherever a sample is linear in its normals (the observed-window
proposal, the free steps). Pairs that mirrored whole paths would cancel it too
but halve the directions the K samples explore, and the KDE's NLL
(``evaluation.metrics``) was measured worse for them (the predictive distribution's results page). Uniforms stay iid.

Predictions draw iid by default (``SamplerOptions.antithetic``): the HDR coverage test
(``evaluation.metrics.predictive_scores``) is exact because a calibrated sampler's
truth and K samples are exchangeable, and dependent samples are not exchangeable
with an independent truth (CHANGELOG: "Predictions draw iid again").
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
PAIRINGS = torch.tensor([[1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])   # step t's partner of row r: PAIRINGS[t % 3, r]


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
    """``normal`` [M, T, D] standard normals and ``uniform`` [M, T, D] uniforms, drawn from ``seed``;
    ``antithetic``: normals balanced in blocks of 4 rows (the module's docstring)."""
    normal: Tensor
    uniform: Tensor
    antithetic: bool = False

    @classmethod
    @lru_cache(maxsize=8)
    def create(cls, seed: int, steps: int, dims: int, rows: int = BANK_ROWS, dtype=torch.float64,
               antithetic: bool = False) -> NoiseBank:
        """The bank of ``seed`` (once per process and arguments: a pure function of them, read-only)."""
        g = torch.Generator().manual_seed(int(seed))
        normal = torch.randn(rows, steps, dims, generator=g, dtype=dtype)
        uniform = torch.rand(rows, steps, dims, generator=g, dtype=dtype)
        if antithetic:
            if rows % 4:
                raise ValueError(f"an antithetic bank needs a multiple of 4 rows, not {rows}")
            q = normal.view(rows // 4, 4, steps, dims)
            for t in range(steps):                       # row r < partner(r) keeps its draw, its partner negates it
                partner = PAIRINGS[t % 3]
                lead = torch.arange(4) < partner
                q[:, ~lead, t] = -q[:, partner[~lead], t]
        return cls(normal, uniform, antithetic)

    def rows(self, keys: Tensor, n_samples: int) -> Tensor:
        """Bank rows of each window's samples: [B, K] long (from a multiple of 4 if the bank is antithetic)."""
        if n_samples > self.normal.shape[0]:
            raise ValueError(f"at most {self.normal.shape[0]} samples per window")
        start = keys - keys % 4 if self.antithetic else keys
        return (start[:, None] + torch.arange(n_samples)) % self.normal.shape[0]

    def draw(self, keys: Tensor, n_samples: int) -> tuple[Tensor, Tensor]:
        """(normals, uniforms) for each window and sample: [B, K, T, D] each."""
        r = self.rows(keys, n_samples)
        return self.normal[r], self.uniform[r]
