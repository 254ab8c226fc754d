"""Hand-worked cases of the geometry, the two learned functions and one interaction step.

Reference vehicle unless stated: at the origin, moving +x at 5 m/s, so its heading is (1, 0) and the
left normal (0, 1). Values below are worked out by hand in the comments.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from osp_pyro.functions import continue_logit, hat_basis, influence, influence_basis, risk_basis
from osp_pyro.geometry import (
    AHEAD_STEPS,
    FAR,
    FLOOR,
    candidates,
    dot2,
    extrapolate_vehicles,
    risk_features,
    vehicle_ahead,
    vehicle_frame,
    vehicle_velocities,
)
from osp_pyro.interaction import interaction, mixture
from osp_pyro.params import OSPParams, get_params

pytestmark = pytest.mark.usefixtures("float64")

F64 = torch.float64
DT = 0.1


def T(x):
    return torch.tensor(x, dtype=F64)


Y0, YV = T([0.0, 0.0]), T([5.0, 0.0])


def frame_of(x, v, y=Y0, y_v=YV):
    return vehicle_frame(T(x), T(v), y, y_v)


# ------------------------------------------------------------------------------------------ vehicle frame
@pytest.mark.parametrize("x, v, x_par, x_perp, is_candidate", [
    # 10 m ahead, 3 m to the right, walking left (toward the line): lateral -3, toward -> x_perp = -3
    ([10.0, -3.0], [0.0, 1.0], 10.0, -3.0, True),
    # same place walking away from the line: x_perp = +3, not a candidate
    ([10.0, -3.0], [0.0, -1.0], 10.0, 3.0, False),
    # 3 m to the left walking right: also toward the line
    ([10.0, 3.0], [0.0, -1.0], 10.0, -3.0, True),
    # behind the vehicle by 3 m (x_par < -l = -2): not a candidate; by 1.5 m: still a candidate
    ([-3.0, -1.0], [0.0, 1.0], -3.0, -1.0, False),
    ([-1.5, -1.0], [0.0, 1.0], -1.5, -1.0, True),
    # lateral 7 m > u_max = 6 m: not a candidate; exactly 6 m: candidate (closed interval)
    ([10.0, -7.0], [0.0, 1.0], 10.0, -7.0, False),
    ([10.0, -6.0], [0.0, 1.0], 10.0, -6.0, True),
    # exactly on the vehicle's line, standing still or walking along it: in its path, a candidate
    ([10.0, 0.0], [0.0, 0.0], 10.0, 0.0, True),
    ([10.0, 0.0], [1.0, 0.0], 10.0, 0.0, True),
    # exactly on the vehicle's position
    ([0.0, 0.0], [0.0, 1.0], 0.0, 0.0, True),
    # stationary pedestrian off the line: not moving toward it, x_perp = +|lateral|
    ([10.0, -3.0], [0.0, 0.0], 10.0, 3.0, False),
])
def test_vehicle_frame_and_candidates(x, v, x_par, x_perp, is_candidate):
    f = frame_of(x, v)
    assert f.has_heading
    assert f.x_par.item() == pytest.approx(x_par, abs=1e-12)
    assert f.x_perp.item() == pytest.approx(x_perp, abs=1e-12)
    assert candidates(f, l=2.0, u_max=6.0).item() is is_candidate


def test_vehicle_frame_rotated_vehicle():
    # Vehicle at (1, 1) moving +y: heading (0, 1), left normal (-1, 0). Pedestrian at (4, 6) walking -x:
    # p = (3, 5): x_par = 5, lateral = -3, v . n = +1 (toward the line) -> x_perp = -3.
    f = vehicle_frame(T([4.0, 6.0]), T([-1.0, 0.0]), T([1.0, 1.0]), T([0.0, 2.0]))
    assert (f.x_par.item(), f.x_perp.item()) == pytest.approx((5.0, -3.0))
    assert candidates(f).item()


def test_stationary_vehicle_has_no_frame():
    # Speed 0: no heading; documented as x_par = 0, x_perp = FAR, never a candidate (even on top of it).
    for x in ([0.0, 0.0], [3.0, -1.0]):
        f = frame_of(x, [0.0, 1.0], y_v=T([0.0, 0.0]))
        assert not f.has_heading
        assert (f.x_par.item(), f.x_perp.item()) == (0.0, FAR)
        assert not candidates(f).item()


def test_candidates_respect_mask_and_l():
    f = frame_of([-1.5, -1.0], [0.0, 1.0])
    assert candidates(f, l=2.0).item() and not candidates(f, l=0.0).item()   # the predictor's l = 0
    assert not candidates(f, mask=torch.tensor(False)).item()


# ------------------------------------------------------------------------------------------ risk features
def test_risk_features_hand_worked():
    # p = (10, -3), w = v - y_v = (-5, 1): |w|^2 = 26, p.w = -53 -> tau = 53/26 s,
    # d^2 = 109 - 53^2/26 = 25/26 (closest point p + tau w = (-5/26, -25/26)).
    rf = risk_features(T([10.0, -3.0]), T([0.0, 1.0]), Y0, YV)
    assert 10 ** rf.log_tau.item() == pytest.approx(53 / 26, rel=1e-12)
    assert 10 ** rf.log_d.item() == pytest.approx(math.sqrt(25 / 26), rel=1e-12)


def test_risk_features_degenerate_cases():
    cases = {
        # moving apart (pedestrian behind, standing): tau < 0 -> tau = d = FAR = 100 -> log10 = 2
        "apart": (T([-10.0, 0.0]), T([0.0, 0.0]), (2.0, 2.0)),
        # zero relative velocity: |w|^2 floored at 1e-3, p.w = 0 -> tau = 0 (floored: log10 = -5), d = |p| = 5
        "same velocity": (T([3.0, 4.0]), T([5.0, 0.0]), (math.log10(FLOOR), math.log10(5.0))),
        # on the vehicle: tau = 0, d = 0, both floored at 1e-5
        "on the vehicle": (T([0.0, 0.0]), T([0.0, 1.0]), (math.log10(FLOOR), math.log10(FLOOR))),
        # standing on its line 10 m ahead: tau = 10/5 = 2 s, exact collision course d = 0 (floored)
        "on the line": (T([10.0, 0.0]), T([0.0, 0.0]), (math.log10(2.0), math.log10(FLOOR))),
        # stationary vehicle, pedestrian walking toward it: w = (-1, 0), p = (4, 3) -> tau = 4, d = 3
        "stationary vehicle": (T([4.0, 3.0]), T([-1.0, 0.0]), (math.log10(4.0), math.log10(3.0))),
    }
    for name, (x, v, (lt, ld)) in cases.items():
        y_v = T([0.0, 0.0]) if name == "stationary vehicle" else YV
        rf = risk_features(x, v, Y0, y_v)
        assert (rf.log_tau.item(), rf.log_d.item()) == pytest.approx((lt, ld), abs=1e-12), name


def test_geometry_never_nan_on_a_grid_of_degenerate_inputs():
    # Positions on/near the vehicle and its line, velocities zero / equal to the vehicle's / opposite.
    pos = T([[0.0, 0.0], [1e-9, 0.0], [10.0, 0.0], [10.0, -3.0], [-10.0, 0.0], [0.0, 6.0]])
    vel = T([[0.0, 0.0], [5.0, 0.0], [-5.0, 0.0], [0.0, 1.0], [1e-12, 0.0]])
    yv = T([[5.0, 0.0], [0.0, 0.0], [1e-9, 0.0], [0.0, -3.0]])
    x, v, y_v = pos[:, None, None], vel[None, :, None], yv[None, None, :]
    f = vehicle_frame(x, v, Y0, y_v)
    rf = risk_features(x, v, Y0, y_v)
    for t in (f.x_par, f.x_perp, rf.log_tau, rf.log_d):
        assert torch.isfinite(t).all()
    inter = interaction(pos[:, None].expand(-1, 5, -1), vel[None].expand(6, -1, -1),
                        Y0.expand(6, 5, 4, 2), y_v.expand(6, 5, 4, 2), torch.ones(6, 5, 4, dtype=torch.bool),
                        get_params("anderson2020-ind"))
    assert not any(torch.isnan(t).any() for t in inter)


def test_vehicle_velocities_and_extrapolation():
    pos = T([[0.0, 0.0], [0.5, 0.0], [1.5, 0.0], [3.0, 0.0]])           # speeds 5, 10, 15 m/s at dt = 0.1
    vel = vehicle_velocities(pos, 0.1)
    assert torch.allclose(vel[:, 0], T([5.0, 5.0, 10.0, 15.0]))       # first frame repeats the second
    ext = extrapolate_vehicles(pos, n_obs=2, dt=0.1)                    # last observed step 0.5 m/frame
    assert torch.allclose(ext[:, 0], T([0.0, 0.5, 1.0, 1.5]))


# ------------------------------------------------------------------------------------------ f_u and f_beta
U = T([-0.4, 1.0, 0.0, 0.3, 0.5, 0.7, 0.1])


def test_f_u_reproduces_nodes_and_interpolates_linearly():
    nodes = torch.arange(7.0)
    assert torch.allclose(influence(nodes, U), U)
    assert influence(T(2.25), U).item() == pytest.approx(0.75 * 0.0 + 0.25 * 0.3)
    assert influence(T(0.5), U).item() == pytest.approx(0.5 * (-0.4) + 0.5 * 1.0)
    s = torch.linspace(0, 6, 61)
    assert torch.allclose(influence(s, U), torch.from_numpy(np.interp(s.numpy(), nodes.numpy(), U.numpy())))
    assert torch.allclose(influence_basis(s).sum(-1), torch.ones(61))   # a partition of unity


def test_f_u_is_symmetric_and_clipped():
    s = torch.linspace(-9, 9, 37)
    assert torch.equal(influence(s, U), influence(-s, U))
    assert torch.allclose(influence(T([6.0, 7.5, 100.0, -100.0]), U), U[-1].expand(4))


B26 = torch.cat([T([0.5]), torch.arange(25.0, dtype=F64) - 12.0])                 # bias 0.5, grid[i, j] = 5 i + j - 12


def test_f_beta_grid_nodes_layout_and_bilinear():
    nodes = [0.0, 0.4, 0.8, 1.2, 1.6]
    for i, ld in enumerate(nodes):               # rows: log10 d
        for j, lt in enumerate(nodes):           # columns: log10 tau
            val = continue_logit(T(lt), T(ld), B26).item()
            assert val == pytest.approx(0.5 + 5 * i + j - 12, abs=1e-12)
    # bilinear: the grid value is linear in (i, j), so interpolation reproduces 5 i + j exactly ...
    assert continue_logit(T(0.5), T(0.3), B26).item() == pytest.approx(0.5 + 5 * 0.75 + 1.25 - 12)
    # ... and for a non-linear grid the cell centre is the mean of its four corners.
    g = torch.zeros(26)
    g[1 + 5 * 1 + 2] = 4.0                       # grid[1, 2] (log10 d = 0.4, log10 tau = 0.8)
    assert continue_logit(T(1.0), T(0.6), g).item() == pytest.approx(1.0)
    assert continue_logit(T(0.8), T(0.4), g).item() == pytest.approx(4.0)


def test_f_beta_clipping_and_basis():
    assert continue_logit(T(-5.0), T(-5.0), B26).item() == pytest.approx(0.5 - 12)        # -> node (0, 0)
    assert continue_logit(T(3.0), T(2.0), B26).item() == pytest.approx(0.5 + 20 + 4 - 12)  # -> node (4, 4)
    assert continue_logit(T(0.8), T(9.0), B26).item() == pytest.approx(0.5 + 20 + 2 - 12)  # d clipped only
    z = risk_basis(torch.rand(100) * 3 - 1, torch.rand(100) * 3 - 1)
    assert torch.allclose(z[:, 0], torch.ones(100)) and torch.allclose(z[:, 1:].sum(-1), torch.ones(100))
    assert torch.equal(hat_basis(T([-1.0, 0.0]), 0.0, 1.6, 5), hat_basis(T([0.0, 0.0]), 0.0, 1.6, 5))


def test_functions_equal_their_design_matrices_with_gradients():
    """f_u and f_beta are evaluated from their grid cell (``functions.cell``); the design matrices the block
    descent solves with must give the same values and the same parameter gradients, clipped regions and nodes
    included, and a NaN input stays NaN (never an index)."""
    g = torch.Generator().manual_seed(3)
    s = torch.cat([torch.rand(400, generator=g, dtype=F64) * 16 - 8, T([0.0, 6.0, -6.0, 1.0, 9.0])])
    lt = torch.cat([torch.rand(400, generator=g, dtype=F64) * 2.4 - 0.4, T([0.0, 1.6, 0.4, 2.0, -1.0])])
    ld = torch.cat([torch.rand(400, generator=g, dtype=F64) * 2.4 - 0.4, T([1.6, 0.0, 0.8, -1.0, 2.0])])
    u = torch.rand(7, generator=g, dtype=F64).requires_grad_()
    beta = torch.randn(26, generator=g, dtype=F64).requires_grad_()
    for fast, dense, param in ((influence(s, u), influence_basis(s) @ u, u),
                               (continue_logit(lt, ld, beta), risk_basis(lt, ld) @ beta, beta)):
        assert torch.allclose(fast, dense, atol=1e-12, rtol=0)
        w = torch.rand(len(fast), generator=g, dtype=F64)
        (g_fast,), (g_dense,) = (torch.autograd.grad((f * w).sum(), param) for f in (fast, dense))
        assert torch.allclose(g_fast, g_dense, atol=1e-12, rtol=0)
    nan = T([float("nan")])
    assert influence(nan, U).isnan().all() and continue_logit(nan, T([0.5]), B26).isnan().all()


# ------------------------------------------------------------------------------------------ interaction
def scene(n: int = 64, seed: int = 0):
    """Random pedestrians around three vehicles, one of them masked out; many candidates, some empty rows."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g) * 16 - 8
    v = torch.randn(n, 2, generator=g)
    y = T([[-6.0, 0.0], [6.0, 2.0], [0.0, -9.0]]).expand(n, 3, 2)
    y_v = T([[5.0, 0.0], [-4.0, 0.0], [0.0, 6.0]]).expand(n, 3, 2)
    mask = torch.tensor([True, True, False]).expand(n, 3)
    return x, v, y, y_v, mask


def test_interaction_probabilities_sum_to_one():
    params = get_params("anderson2020-ind")
    inter = interaction(*scene(), params)
    n_cand = inter.candidate.sum(-1)
    assert (n_cand == 0).any() and (n_cand == 1).any() and (n_cand == 2).any()
    att = inter.log_attention.exp()
    assert torch.allclose(att.sum(-1), (n_cand > 0).double())                          # 1, or 0 if R_t empty
    assert torch.isneginf(inter.log_attention[~inter.candidate]).all()
    assert not inter.candidate[:, 2].any()                                             # masked vehicle
    assert torch.allclose(inter.log_continue.exp() + inter.log_yield.exp(), torch.ones(64, 3))
    # attention is the softmax of risk = -beta . z over R_t, yield is sigmoid(risk)
    rows = n_cand == 2
    risk = inter.log_yield - inter.log_continue                                         # = -beta . z
    ratio = (inter.log_attention[rows, 0] - inter.log_attention[rows, 1])
    assert torch.allclose(ratio, risk[rows, 0] - risk[rows, 1])
    assert torch.allclose(inter.log_yield.exp(), torch.sigmoid(risk))


def test_interaction_influence_uses_x_perp():
    params = OSPParams(u=tuple(U.tolist()))
    x, v, y, y_v, mask = scene()
    inter = interaction(x, v, y, y_v, mask, params)
    f = vehicle_frame(x[:, None], v[:, None], y, y_v)
    assert torch.allclose(inter.influence, influence(f.x_perp, U))


def test_mixture_weights_normalised_and_factors():
    params = get_params("anderson2020-dut")
    inter = interaction(*scene(), params)
    log_w, factor = mixture(inter)
    assert log_w.shape == factor.shape == (64, 4)
    assert torch.allclose(torch.logsumexp(log_w, -1), torch.zeros(64), atol=1e-12)
    assert torch.equal(factor[:, :3], inter.influence) and torch.equal(factor[:, 3], torch.ones(64))
    empty = ~inter.any_candidate
    assert torch.equal(log_w[empty, 3], torch.zeros(int(empty.sum())))                 # all mass on continue


def test_mixture_with_no_vehicles():
    # V = 0 (e.g. a window without vehicles): one component, continue with weight 1.
    # (Regression: the factor of the continue component used to come out with shape [..., 0].)
    x, v, y, y_v, mask = scene(5)
    inter = interaction(x, v, y[:, :0], y_v[:, :0], mask[:, :0], get_params("anderson2020-ind"))
    log_w, factor = mixture(inter)
    assert log_w.shape == factor.shape == (5, 1)
    assert torch.equal(log_w, torch.zeros(5, 1)) and torch.equal(factor, torch.ones(5, 1))


def test_vehicle_ahead_is_the_candidate_test_along_the_constant_velocity_path():
    """``vehicle_ahead`` against a plain loop: step t of the constant-velocity path (the mean of the last 10
    observed steps) from x_{T_obs-1} + t v dt, judged by ``candidates`` against each vehicle at frame T_obs-1+t."""
    g = torch.Generator().manual_seed(0)
    B, V, n_obs, L = 60, 3, 12, 30
    params = OSPParams()
    heading = torch.rand(B, 1, generator=g, dtype=F64) * 2 * math.pi
    speed = torch.rand(B, 1, generator=g, dtype=F64) * 2.0
    vel = torch.cat([heading.cos(), heading.sin()], -1) * speed                              # [B, 2]
    steps = torch.arange(n_obs, dtype=F64)[None, :, None]
    observed = vel[:, None] * DT * steps + 0.02 * torch.randn(B, n_obs, 2, generator=g, dtype=F64)
    start = (torch.rand(B, V, 2, generator=g, dtype=F64) - 0.5) * 30
    car_v = torch.randn(B, V, 2, generator=g, dtype=F64) * 4
    car_v[:, 0] = 0.2                                                                 # slower than min speed: never
    frames = torch.arange(L, dtype=F64)[None, None, :, None]
    vehicles = start[:, :, None] + car_v[:, :, None] * DT * frames                     # [B, V, L, 2]
    mask = torch.rand(B, V, generator=g) < 0.9
    got = vehicle_ahead(observed, vehicles, mask, params)
    v_cv = (observed[:, -1] - observed[:, -1 - AHEAD_STEPS]) / (AHEAD_STEPS * DT)
    want = torch.zeros(B, dtype=torch.bool)
    y_v = vehicle_velocities(vehicles, DT)
    for b in range(B):
        for t in range(L - n_obs):
            x = observed[b, -1] + t * DT * v_cv[b]
            for j in range(V):
                f = vehicle_frame(x, v_cv[b], vehicles[b, j, n_obs - 1 + t], y_v[b, j, n_obs - 1 + t],
                                  min_speed=params.min_vehicle_speed)
                want[b] |= bool(candidates(f, l=params.l, u_max=params.u_max)) and bool(mask[b, j])
    assert torch.equal(got, want) and 5 < int(want.sum()) < B - 5
    assert not vehicle_ahead(observed[:, :1], vehicles, mask, params).any()            # no velocity: no context
    assert not vehicle_ahead(observed, vehicles[:, :, :n_obs], mask, params).any()     # no later frame


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dot2_is_the_sum_of_products_to_the_bit(dtype):
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(300, 1, 7, 2, generator=g, dtype=dtype) * 10, torch.randn(300, 3, 7, 2, generator=g, dtype=dtype)
    assert torch.equal(dot2(a, b), (a * b).sum(-1))
    assert dot2(torch.tensor([3.0, 4.0]), torch.tensor([0.5, -1.0])).item() == 3.0 * 0.5 - 4.0
