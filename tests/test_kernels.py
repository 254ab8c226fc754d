"""The fused C++ kernels (``inference.util.kernels``) against the torch code they replace: bit for bit, piece by piece
and through the sampler (samples, weights, ESS, decisions), on random and DUT inputs. In CI (``CI=true``) the
kernels must be the ones in use: a missing or stale build fails here instead of timing the torch fallback."""
from __future__ import annotations

import os

import pytest
import torch

from inference.util import kernels

pytestmark = pytest.mark.usefixtures("one_thread")

needs_kernel = pytest.mark.skipif(kernels.load_module() is None and os.environ.get("CI") != "true",
                                  reason="fused kernels not built (python -m inference.cli.kernels build)")


def test_ci_runs_the_fused_kernels():
    """CI builds the kernels in setup.sh; there they must load (and so be what bench predict measures)."""
    if os.environ.get("CI") != "true":
        pytest.skip("outside CI the torch fallback is allowed")
    assert kernels.in_use() == "fused", (
        f"the fused kernels are not in use: {kernels.BUILD_DIR / (kernels.module_name() + '.so')} missing or not "
        f"for capability {kernels.capability()}; run python -m inference.cli.kernels build")


def test_more_threads_use_the_torch_path():
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert kernels.fused() is None
    finally:
        torch.set_num_threads(old)


@pytest.fixture
def path(monkeypatch):
    """Switch between the torch path and the fused one: ``path("torch")`` / ``path("fused")``."""
    def use(mode: str) -> None:
        monkeypatch.setenv("OSP_KERNEL", mode)
        kernels.reload()
    yield use
    monkeypatch.delenv("OSP_KERNEL", raising=False)
    kernels.reload()


@needs_kernel
@pytest.mark.parametrize("n", [1, 5, 16, 31, 32, 33, 100, 1000, 4097, 70001])
def test_transcendentals_equal_torch(n):
    """log10_ / exp_ (MKL's VML), sigmoid and hypot (with the scalar tail of torch's vector loop) as torch's."""
    k = kernels.fused()
    g = torch.Generator().manual_seed(n)
    x = torch.rand(n, generator=g) * 20 + 1e-6
    y = torch.randn(n, generator=g) * 6
    assert torch.equal(k.log10(x), x.log10())
    assert torch.equal(k.exp(y), y.exp())
    assert torch.equal(k.sigmoid(y), torch.sigmoid(y))
    assert torch.equal(k.hypot(x, y), torch.hypot(x, y))




@needs_kernel
@pytest.mark.parametrize("preset", ["osp-pyro-dut", "anderson2020-ind"])
@pytest.mark.parametrize("n", [1, 7, 33, 5000])
def test_logit_and_influence_equal_torch(preset, n):
    """Risk.logit (grid_sample's bilinear sum, the moving-apart case, the floors) and functions.influence."""
    from inference.sampling.kernel import Kernel
    from osp_pyro.functions import influence
    from osp_pyro.params import get_params
    p = get_params(preset)
    kn = Kernel.of(p, p.l, torch.float32)
    k = kernels.fused()
    g = torch.Generator().manual_seed(n)
    px, py = torch.randn(n, generator=g) * 10, torch.randn(n, generator=g) * 10
    wx, wy = torch.randn(n, generator=g) * 3, torch.randn(n, generator=g) * 3
    wx[::3] = 0.0                                                     # |w|^2 below EPS_V
    px[::5], py[::5] = 1e-7, 0.0                                      # d below FLOOR
    pp = torch.addcmul(px * px, py, py)
    ref = kn.risk.logit(px, py, pp, wx.clone(), wy.clone())
    assert torch.equal(k.logit(px, py, pp, wx, wy, kn.risk.grid.reshape(-1).contiguous(), kn.risk.constants()), ref)
    lat = torch.randn(n, generator=g) * 4
    lat[::4] = 0.0
    lat[1::9] = 100.0                                                 # past u_max
    assert torch.equal(k.influence(lat, kn.u, p.u_max), influence(lat, kn.u, p.u_max))


@pytest.fixture(scope="module")
def dut_windows():
    from osp_pyro.data import dut_10hz_path, load, make_windows
    return make_windows(load(dut_10hz_path(), "tt"))


def both_paths(path, windows, preset: str, config=None, out_dtype=None) -> tuple:
    """The sampler's prediction of ``windows`` by the torch path, then the fused one (``run_chunks``, unchecked:
    one sample per window gives non-finite values on either path)."""
    from inference.sampling import make_context, run_chunks
    from inference.types import PredictConfig
    from osp_pyro.params import get_params
    params = get_params(preset)
    config = config or PredictConfig(n_samples=100)
    out = []
    for mode in ("torch", "fused"):
        path(mode)
        assert kernels.in_use() == mode
        ctx = make_context(params, config, windows.n_obs, windows.n_pred)
        out.append(run_chunks(windows, params, config, ctx, 512, out_dtype=out_dtype)[0])
    return tuple(out)


def assert_same(a, b) -> None:
    """Bit for bit (NaN where the other has NaN)."""
    for name in ("samples", "weights", "ess", "p_attention", "p_none", "p_yield", "p_scale"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert torch.equal(x.isnan(), y.isnan()), name
            assert torch.equal(x.nan_to_num(), y.nan_to_num()), f"{name}: max |diff| {float((x - y).abs().max())}"


@needs_kernel
@pytest.mark.parametrize("preset,out_dtype", [("osp-pyro-dut", torch.float64), ("osp-pyro-dut", torch.float32),
                                              ("anderson2020-ind", torch.float64)])
def test_sampler_equal_on_dut(path, dut_windows, preset, out_dtype):
    """Every 40th DUT pedestrian-window, weak ones among them (collapsed weights, the gain-h refinement): J = 8
    scale classes (``ClassDraws``) and J = 1 (``BankDraws``, no class factors); samples written as float64 and as
    float32 (the forecast store's, rounded once)."""
    w = dut_windows.select(torch.arange(0, len(dut_windows), 40))
    a, b = both_paths(path, w, preset, out_dtype=out_dtype)
    assert float(a.ess.min()) < 50.0                                   # some weak windows are in
    assert_same(a, b)


@needs_kernel
def test_sampler_equal_edge_cases(path, dut_windows):
    """One sample per window; no vehicles (nothing for the kernels to do); the float64 hot loop (torch path)."""
    from inference.types import PredictConfig
    w = dut_windows.select(torch.arange(3, len(dut_windows), 97))
    assert_same(*both_paths(path, w, "osp-pyro-dut", PredictConfig(n_samples=1)))
    assert_same(*both_paths(path, w, "osp-pyro-dut", PredictConfig(n_samples=20, vehicles="none")))
    assert_same(*both_paths(path, w, "osp-pyro-dut", PredictConfig(n_samples=20, options={"dtype": "float64"})))


@needs_kernel
def test_forward_equal_on_simulated_scene(path):
    """The embedded simulated scene (``osp_pyro.simulate``, strong yielding): the same yields and evaluated steps."""
    from inference.types import PredictConfig
    from osp_pyro.data import make_windows
    from osp_pyro.simulate import embedded_scene
    w = make_windows(embedded_scene().table)
    for preset in ("osp-pyro-dut", "anderson2020-ind"):
        a, b = both_paths(path, w, preset, PredictConfig(n_samples=50))
        assert_same(a, b)
        assert a.info["fwd_yields"] == b.info["fwd_yields"] > 0
        assert a.info["fwd_window_steps"] == b.info["fwd_window_steps"]


@needs_kernel
@pytest.mark.parametrize("K", [1, 100])
@pytest.mark.parametrize("classes", [True, False])
def test_radii_equal_torch(path, K, classes):
    """forward.radii (the skip test's balls) on random deviations, with and without class factors."""
    from inference.sampling import make_context
    from inference.sampling.forward import radii
    from inference.types import PredictConfig
    from osp_pyro.params import get_params
    ctx = make_context(get_params("osp-pyro-dut"), PredictConfig(n_samples=K), 30, 50)
    g = torch.Generator().manual_seed(K)
    Bw = 77
    key = torch.randint(0, ctx.bank.rows, (Bw,), generator=g)
    dv = torch.rand(Bw, K, generator=g)
    scale = torch.rand(Bw, K, generator=g) * 2 if classes else None
    out = []
    for mode in ("torch", "fused"):
        path(mode)
        out.append(radii(ctx, dv, key, scale, 50))
    for a, b in zip(*out):
        assert torch.equal(a, b)



@needs_kernel
@pytest.mark.parametrize("out_dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("classes", [True, False])
def test_assembly_with_yields_equal_torch(path, monkeypatch, out_dtype, classes):
    """forward's assembly with the yield corrections (yield_jumps folded into steps.cpp's assemble): samples that
    yield at one step, at several, twice at one step (summed in the calls' order), at the first and the last step,
    and none; with and without class factors."""
    from inference.sampling import forward as fwd
    from inference.sampling import make_context
    from inference.sampling.vehicles import Vehicles
    from inference.types import PredictConfig
    from osp_pyro.params import get_params
    B, K, n_obs, n_pred = 9, 20, 30, 50
    ctx = make_context(get_params("osp-pyro-dut"), PredictConfig(n_samples=K), n_obs, n_pred)
    g = torch.Generator().manual_seed(K + classes)
    key = torch.randint(0, ctx.bank.rows, (B,), generator=g)
    rows = key[:, None] + torch.arange(K)
    v29 = torch.randn(B, K, 2, generator=g, dtype=torch.float64)
    origin = torch.randn(B, 2, generator=g, dtype=torch.float64) * 1e3
    scale = torch.rand(B, K, generator=g, dtype=torch.float64) * 2 if classes else None
    deltas = []
    for c in range(40):
        idx = torch.randint(0, (B - 1) * K, (int(torch.randint(1, 60, (1,), generator=g)),), generator=g).unique()
        j = (0, n_pred - 1)[c % 2] if c < 2 else int(torch.randint(0, n_pred, (1,), generator=g))
        deltas.append((idx, torch.full_like(idx, j), torch.randn(len(idx), 2, generator=g) * 0.1))
    deltas.append((deltas[3][0][:4], deltas[3][1][:4], torch.randn(4, 2, generator=g)))      # same samples, same step
    L = n_obs + n_pred
    ones = torch.ones(B, 1, L, 2, dtype=torch.float64)
    veh = Vehicles(ones, ones, ones, ones, torch.ones(B, 1, L, dtype=torch.bool), torch.ones(B, 1, dtype=torch.bool), 0.1)

    class Stepped:                     # the forward's steps replaced by the corrections above
        def __init__(self, *args, **kwargs):
            self.stats, self.deltas = {}, deltas

        def run(self, n):
            pass
    monkeypatch.setattr(fwd, "Forward", Stepped)
    out = []
    for mode in ("torch", "fused"):
        path(mode)
        buf = torch.zeros(B, K, n_pred, 2, dtype=out_dtype)
        out.append(fwd.forward(ctx, origin, v29, veh, rows, n_obs, n_pred, v29[:, 0], buf, scale)[0])
    assert torch.equal(out[0], out[1])
    deltas.clear()                                          # the corrections did move the samples that yielded
    free = fwd.forward(ctx, origin, v29, veh, rows, n_obs, n_pred, v29[:, 0], torch.zeros_like(out[1]), scale)[0]
    moved = (free != out[1]).flatten(2).any(-1)             # [B, K]
    assert moved[:-1].any() and not moved[-1].any()         # the last window's samples never yield


@needs_kernel
@pytest.mark.parametrize("far", [None, 0.3, -1.0])
def test_logit_grid_edges_equal_torch(far):
    """Risk.logit at the grid's edges (distances and times far below and above its range: both clamps, the last
    row and column), exactly on grid nodes, and a far end inside the grid (far < 1: the blend, not the shift)."""
    from dataclasses import replace

    from inference.sampling.kernel import Kernel
    from osp_pyro.params import get_params
    p = get_params("osp-pyro-dut")
    risk = Kernel.of(p, p.l, torch.float32).risk
    risk = risk if far is None else replace(risk, far=far)
    k = kernels.fused()
    g = torch.Generator().manual_seed(7)
    n = 4000
    mag = 10.0 ** torch.randint(-6, 5, (n,), generator=g).float()             # 1e-6 .. 1e4 m
    px, py = torch.randn(n, generator=g) * mag, torch.randn(n, generator=g) * mag
    wx = torch.randn(n, generator=g) * 10.0 ** torch.randint(-4, 3, (n,), generator=g).float()
    wy = torch.randn(n, generator=g)
    px[:50], py[:50], wx[:50], wy[:50] = 0.0, 0.0, 1.0, 0.0                  # on the vehicle
    px[50:100], py[50:100], wx[50:100], wy[50:100] = -1.0, 0.0, 1.0, 0.0      # tau = 1, d at its floor
    pp = torch.addcmul(px * px, py, py)
    ref = risk.logit(px, py, pp, wx.clone(), wy.clone())
    assert torch.equal(k.logit(px, py, pp, wx, wy, risk.grid.reshape(-1).contiguous(), risk.constants()), ref)


@needs_kernel
@pytest.mark.parametrize("L", [32, 58, 63])
def test_sum_sq_increments_equal_torch(path, L):
    """ClassDraws.sum_sq_increments (torch.sum's order over a row of L increments), random draws and tables."""
    from inference.sampling.weights import ClassDraws
    g = torch.Generator().manual_seed(L)
    J, M, B, K = 3, 500, 77, 40
    diff = torch.randn(J * M, L, generator=g) * torch.rand(J * M, 1, generator=g)
    rel_diff = torch.randn(J * B, L, generator=g) * 0.3
    cls = torch.randint(0, J, (B, K), generator=g)
    dev_row = cls * M + torch.randint(0, M, (B, K), generator=g)
    mean_row = cls * B + torch.arange(B)[:, None]
    tables = type("Tables", (), {"diff": diff})()
    draws = ClassDraws(tables, None, None, rel_diff, dev_row, mean_row, cls, None, None)
    out = []
    for mode in ("torch", "fused"):
        path(mode)
        out.append(draws.sum_sq_increments(block=256))
    assert out[1].dtype == torch.float64 and torch.equal(out[0], out[1])


@needs_kernel
@pytest.mark.parametrize("V", [1, 5])
def test_thresholds_equal_torch(V):
    """Forward's skip-test thresholds: random vehicles, some not ok, some on the ball centre's normal line (lat = 0)
    and NaN frames."""
    from inference.sampling import make_context
    from inference.sampling.forward import thresholds
    from inference.types import PredictConfig
    from osp_pyro.params import get_params
    ctx = make_context(get_params("osp-pyro-dut"), PredictConfig(n_samples=10), 30, 50)
    g = torch.Generator().manual_seed(V)
    Bw, n_pred = 33, 50
    y = torch.randn(Bw, V, n_pred, 2, generator=g) * 20
    ang = torch.rand(Bw, V, n_pred, generator=g) * 6.3
    h = torch.stack([ang.cos(), ang.sin()], -1)
    n = torch.stack([-h[..., 1], h[..., 0]], -1)
    vc = torch.randn(Bw, 2, generator=g)
    y[0, :, 0] = 0.0                                            # step 0, window 0: the vehicle at the centre
    y[1, :, 3, 0] = float("nan")
    ok = torch.rand(Bw, V, n_pred, generator=g) > 0.2
    Rv = torch.rand(Bw, n_pred, generator=g) * 3 - 1
    ref = thresholds(ctx, y, h, n, vc, ok, Rv[:, None], n_pred)
    yv = torch.randn(Bw, V, n_pred, 2, generator=g)
    out, table = kernels.fused().thresholds(y, yv, h, n, vc, ok, Rv, ctx.params.dt, ctx.kernel.l, ctx.params.u_max)
    assert torch.equal(ref.isnan(), out.isnan()) and torch.equal(ref.nan_to_num(), out.nan_to_num())
    ref_table = torch.cat([y, yv, h, n], -1).transpose(1, 2).reshape(-1, 8)
    assert torch.equal(ref_table.isnan(), table.isnan()) and torch.equal(ref_table.nan_to_num(), table.nan_to_num())
    assert ref.isinf().any() and ref.isnan().any()                 # not ok, and the NaN frame
