"""Kernels of ``steps.cpp`` against the torch code they replace, bit for bit: the decisions' reduction
(``reduce_block`` vs ``sampling.decisions``: blocks of g = 1..3 slots, and g = 4, which stays on the torch path;
float32 and float64 responsibilities; draws with no candidate; K of 1, 100 and 255, the lengths whose sums'
orders the kernel has) and the class mixture's offsets (``class_offsets`` vs ``weights.class_offsets``)."""
from __future__ import annotations

import os

import pytest
import torch

from inference.sampling.decisions import Responsibilities, reduce_decisions
from inference.util import kernels

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.skipif(kernels.load_module() is None and os.environ.get("CI") != "true",
                                 reason="fused kernels not built (python -m inference.cli.kernels build)")]


def blocks(gen: torch.Generator, B: int, n: int, V: int, K: int, dtype: torch.dtype) -> list[Responsibilities]:
    """Random blocks of unique (window, step) pairs with distinct slots: some draws have no candidate (every
    attention 0), g = 1 attention is 0 or 1 (the single-candidate kernel's), g > 1 a probability split."""
    pairs = torch.randperm(B * n, generator=gen)
    out, start = [], 0
    for g, P in ((1, 40), (2, 25), (3, 9), (4, 5), (1, 7)):
        pr = pairs[start:start + P]
        start += P
        slot = torch.stack([torch.randperm(V, generator=gen)[:g] for _ in range(P)])
        some = (torch.rand(P, K, 1, generator=gen) < 0.7).to(dtype)
        if g == 1:
            att = some
        else:
            u = torch.rand(P, K, g + 1, generator=gen, dtype=torch.float64)
            att = (u[..., :g] / u.sum(-1, keepdim=True)).to(dtype) * some       # the rest of the mass: yield
        yld = torch.rand(P, K, generator=gen).to(dtype) * some[..., 0]
        out.append(Responsibilities(pr // n, pr % n, slot, att, yld))
    return out


@pytest.mark.parametrize("K", [1, 100, 255])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_reduce_decisions_equal_torch(monkeypatch, K, dtype):
    gen = torch.Generator().manual_seed(K)
    B, n, V = 31, 29, 6
    bl = blocks(gen, B, n, V, K, dtype)
    w = torch.softmax(torch.randn(B, K, generator=gen, dtype=torch.float64) * 4, -1)
    out = []
    for mode in ("torch", "fused"):
        monkeypatch.setenv("OSP_KERNEL", mode)
        kernels.reload()
        assert kernels.in_use() == mode
        out.append(reduce_decisions(bl, w, n, V))
    monkeypatch.delenv("OSP_KERNEL")
    kernels.reload()
    for a, b in zip(*out):
        assert a.dtype == b.dtype == torch.float64 and torch.equal(a, b)
    assert (out[1].p_yield > 0).any() and (out[1].p_attention > 0).any() and (out[1].p_none < 1).any()


@pytest.mark.parametrize("B", [1, 37, 500])
def test_class_offsets_equal_torch(B):
    """Random class means of several magnitudes (|rel| near 0 too), classes without draws (frac 0)."""
    from inference.sampling.weights import class_offsets
    gen = torch.Generator().manual_seed(B)
    J, T = 8, 30
    means = torch.randn(J, B, T, 2, generator=gen, dtype=torch.float64) * torch.logspace(-6, 2, J, dtype=torch.float64
                                                                                        )[:, None, None, None]
    frac = torch.rand(J, B, generator=gen, dtype=torch.float64) * (torch.rand(J, B, generator=gen) < 0.6)
    frac[0] = 0.5
    frac = frac / frac.sum(0)
    centre = (frac[..., None, None] * means).sum(0)
    means[1, 0] = centre[0]                                           # a class mean at the centre: |rel| = 0
    max_dev = torch.rand(J, T, generator=gen, dtype=torch.float64) * 3
    ref = class_offsets(means, centre, frac, max_dev, torch.float32)
    got = kernels.fused().class_offsets(means, centre, frac, max_dev)
    for a, b in zip(ref, got):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)


@pytest.mark.parametrize("hot", [torch.float32, torch.float64])
@pytest.mark.parametrize("bank_bound", [False, True])
def test_pair_tables_equal_torch(monkeypatch, hot, bank_bound):
    """Vehicles.pair_tables: random vehicles near the pedestrian (some within the candidate region, some on its
    normal line, lat = 0), NaN frames, slow and masked vehicles; the draws' bound per window or per step."""
    from inference.sampling.vehicles import Vehicles
    gen = torch.Generator().manual_seed(7 + bank_bound)
    B, V, L, n = 23, 3, 40, 29
    obs = torch.randn(B, n + 1, 2, generator=gen, dtype=torch.float64) * 3
    pos = obs[:, None, :1] + torch.randn(B, V, L, 2, generator=gen, dtype=torch.float64) * 5
    vel = torch.randn(B, V, L, 2, generator=gen, dtype=torch.float64) * 4
    pos[0, 0, 3] = float("nan")
    vel[1, 1, 5] = float("nan")
    vel[2, 2, :] = 0.0
    speed = vel.norm(dim=-1)
    heading = vel / speed.clamp_min(0.5)[..., None]
    normal = torch.stack([-heading[..., 1], heading[..., 0]], -1)
    pos[3, 0, 4] = obs[3, 4] - 2.0 * heading[3, 0, 4]           # on the vehicle's line: lat = 0
    mask = torch.rand(B, V, generator=gen) < 0.8
    veh = Vehicles(pos, vel, heading, normal, mask[..., None] & (speed > 0.5), mask, 0.5)
    vmean = torch.randn(B, n + 1, 2, generator=gen, dtype=torch.float64)
    max_dev = (torch.rand(n + 1, generator=gen, dtype=torch.float64) if bank_bound else
               torch.rand(B, 1, n + 1, generator=gen, dtype=torch.float64)) * 2
    out = []
    for mode in ("torch", "fused"):
        monkeypatch.setenv("OSP_KERNEL", mode)
        kernels.reload()
        out.append(veh.pair_tables(obs[:, :n], vmean, max_dev, 2.0, 6.0, hot))
    monkeypatch.delenv("OSP_KERNEL")
    kernels.reload()
    for a, b in zip(*out):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a.isnan(), b.isnan())
        assert torch.equal(a.nan_to_num(), b.nan_to_num())
    assert out[0][0].any() and not out[0][0].all()
