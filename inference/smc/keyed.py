"""Keyed random numbers for the particle filter: a counter-based hash of (seed, key, step, stream, particle).

A filter step draws uniforms for the decisions and the resampling, and the final pass draws normals, for each
row (a window or a pedestrian) at each step. They must not depend on which rows share a batch, how a run is
chunked, or (streaming) how many frames have come before: so each number is a pure function of its coordinates,
``splitmix64`` (Steele, Lea and Flood 2014) of their combination, in torch int64 arithmetic (multiplication wraps
modulo 2^64; the logical shifts are arithmetic shifts masked). Any step of any row can be drawn on its own.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

_GOLDEN = -7046029254386353131       # 0x9E3779B97F4A7C15 as a signed int64
_MIX1 = -4658895280553007687         # 0xBF58476D1CE4E5B9
_MIX2 = -7723592293110705685         # 0x94D049BB133111EB
_STEP = 0x2545F4914F6CDD1D           # odd multipliers spreading the coordinates before the mix
_STREAM = 0x27BB2EE687B0B0FD
_PARTICLE = 0x165667B19E3779F9

STREAMS = {"decision": 1, "resample": 2, "normal_a": 3, "normal_b": 4, "anchor_a": 5, "anchor_b": 6}


def _word(x: int) -> int:
    """A Python integer as the signed int64 of its low 64 bits (what torch's wrapping arithmetic would hold)."""
    x &= (1 << 64) - 1
    return x - (1 << 64) if x >= 1 << 63 else x


def _shr(x: Tensor, n: int) -> Tensor:
    """Logical right shift of int64 ``x`` by ``n`` bits."""
    return (x >> n) & ((1 << (64 - n)) - 1)


def mix(x: Tensor) -> Tensor:
    """splitmix64's finaliser of int64 ``x`` (a bijection of 64-bit words)."""
    x = x + _GOLDEN
    x = (x ^ _shr(x, 30)) * _MIX1
    x = (x ^ _shr(x, 27)) * _MIX2
    return x ^ _shr(x, 31)


def uniforms(seed: int, keys: Tensor, step: Tensor | int, stream: str, n: int) -> Tensor:
    """[P, n] float64 uniforms in (0, 1) of rows ``keys`` [P] at ``step`` (an int or [P]) for particles 0..n-1."""
    step = torch.as_tensor(step, dtype=torch.int64).expand(len(keys))
    base = mix(mix(keys.to(torch.int64) + _word(int(seed) * _STREAM)) + step * _STEP + _word(STREAMS[stream] * _STREAM))
    x = mix(base[:, None] + torch.arange(n, dtype=torch.int64) * _PARTICLE)
    return (_shr(x, 11).to(torch.float64) + 0.5) * 2.0 ** -53


def normals(seed: int, keys: Tensor, step: Tensor | int, n: int, stream: str = "normal") -> Tensor:
    """[P, n, 2] standard normals (Box-Muller of two keyed uniforms) of rows ``keys`` at ``step``, from the
    streams ``normal`` (the draws) or ``anchor`` (the filter's look at the decision probabilities)."""
    a = uniforms(seed, keys, step, f"{stream}_a", n)
    b = uniforms(seed, keys, step, f"{stream}_b", n)
    r = torch.sqrt(-2.0 * torch.log(a))
    return torch.stack([r * torch.cos(2 * math.pi * b), r * torch.sin(2 * math.pi * b)], -1)


__all__ = ["STREAMS", "mix", "normals", "uniforms"]
