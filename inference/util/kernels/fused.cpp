// Fused kernels of the sampler's hot loops: the same arithmetic as the torch code they replace, op for op.
//
// Equality with torch (float32) rests on three things, each checked by tests/test_kernels.py:
//   * plain + - * / are IEEE and identical in scalar and vector form; this file is built with
//     -ffp-contract=off so that the compiler fuses nothing on its own;
//   * where torch's kernel is an FMA (addcmul, add with alpha, lerp), this code calls std::fma;
//   * the transcendental functions are torch's own: MKL's VML for log10_ and exp_ (as at::vml calls it), and
//     at::vec::Vectorized<float> of the CPU capability torch dispatches to (Sleef) for sigmoid and hypot, built with
//     the same -m flags; where a torch op runs its scalar fallback on the last
//     n % (2 x lanes) elements of a call (cpu_kernel_vec: sigmoid, hypot), the same elements take std:: here.
// Shapes are given as comments; every tensor is contiguous (the Python side makes sure).
#include "numerics.h"
#include "steps.h"

// One free step j of Forward.run (inference/sampling/forward.py) for the fast kernel without transient or drift:
// the skip test, then step_single's and step_pair's draws and their yield corrections. Windows with more than
// one possible vehicle when V != 2 are left to step_general (returned). In place: rcorr [Bw], cx, cy [Bw, K].
// Returns (multi [m] int64, yw [Y] int64 window positions, yk [Y] int64 samples, dd [Y, 2] corrections,
// counts [2] int64: window steps, samples).
std::vector<at::Tensor> forward_step(
    int64_t j, at::Tensor R0j, at::Tensor rcorr, at::Tensor thresh_j, at::Tensor key, at::Tensor v29x,
    at::Tensor v29y, at::Tensor cx, at::Tensor cy, at::Tensor scale, at::Tensor ccz_x, at::Tensor ccz_y,
    at::Tensor cz_x, at::Tensor cz_y, at::Tensor thr, at::Tensor uniform, at::Tensor table, int64_t n_pred,
    at::Tensor grid, at::Tensor u, std::vector<double> c, bool pair) {
  const int64_t Bw = v29x.size(0), K = v29x.size(1), V = thresh_j.size(1), S2 = ccz_x.size(1);
  const double dt = c[0], sv = c[1];
  const float l_neg = static_cast<float>(-c[2]), u_max = static_cast<float>(c[3]);
  const Risk risk = risk_at(grid.data_ptr<float>(), c, 4);
  const float* up = u.data_ptr<float>();
  const int n_u = static_cast<int>(u.size(0));
  const float ustep = static_cast<float>((c[3] - 0.0) / (n_u - 1));
  const float f_dtsv = static_cast<float>(dt * sv), f_dtj = static_cast<float>(dt * j), f_sv = static_cast<float>(sv);
  const float f_dt = static_cast<float>(dt);
  const float* R0 = R0j.data_ptr<float>();
  float* rc = rcorr.data_ptr<float>();
  const float* th = thresh_j.data_ptr<float>();
  const int64_t* kp = key.data_ptr<int64_t>();
  const float *px29 = v29x.data_ptr<float>(), *py29 = v29y.data_ptr<float>();
  float *pcx = cx.data_ptr<float>(), *pcy = cy.data_ptr<float>();
  const float* ps = scale.numel() ? scale.data_ptr<float>() : nullptr;
  const int64_t row = j * S2;
  const float *a_cx = ccz_x.data_ptr<float>() + row, *a_cy = ccz_y.data_ptr<float>() + row;
  const float *a_zx = cz_x.data_ptr<float>() + row, *a_zy = cz_y.data_ptr<float>() + row;
  const float *a_thr = thr.data_ptr<float>() + row, *a_uni = uniform.data_ptr<float>() + row;
  const float* tab = table.data_ptr<float>();

  // the skip test of every window first (Forward.possible: before any of this step's corrections)
  std::vector<int8_t> kind(Bw, 0);         // 0 skip, 1 single, 2 pair, 3 general
  std::vector<int64_t> slot(Bw, 0), multi;
  int64_t n_single = 0, n_pair = 0, steps = 0;
  for (int64_t w = 0; w < Bw; ++w) {
    const float r = R0[w] + rc[w];
    const float* tw = th + w * V;
    int64_t np = 0;
    for (int64_t i = 0; i < V; ++i) np += r >= tw[i];            // branch-free: most windows have none
    if (np == 0) continue;
    int64_t first = 0;
    while (!(r >= tw[first])) ++first;
    ++steps;
    if (np == 1) {
      kind[w] = 1;
      slot[w] = first;
      ++n_single;
    } else if (pair) {
      kind[w] = 2;
      ++n_pair;
    } else {
      kind[w] = 3;
      multi.push_back(w);
    }
  }
  std::vector<float> xx(K), xy(K), vx(K), vy(K), buf(8 * K), z0(K), z1(K), lat0(K), lat1(K), c0(K), c1(K);
  std::vector<int> idx(K);
  std::vector<Yield> ys, y0s, y1s;            // in torch's order: the single path's, then the pair's y0, y1
  int64_t pair_rank = 0;
  const int64_t n_pair_el = n_pair * K;

  auto state = [&](int64_t w) {              // Forward.state (scale or not; sigma_v > 0; no transient or drift)
    const int64_t o = kp[w], b = w * K;
#pragma GCC ivdep
    for (int64_t k = 0; k < K; ++k) {      // ivdep: the outputs (xx, xy, vx, vy) alias no input
      float s = ps ? ps[b + k] : 1.0f;
      float tx = a_cx[o + k], ty = a_cy[o + k], zx = a_zx[o + k], zy = a_zy[o + k];
      if (ps) {
        tx = tx * s;
        ty = ty * s;
        zx = zx * s;
        zy = zy * s;
      }
      xx[k] = std::fma(px29[b + k], f_dtj, tx * f_dtsv) + pcx[b + k];
      xy[k] = std::fma(py29[b + k], f_dtj, ty * f_dtsv) + pcy[b + k];
      vx[k] = zx * f_sv + px29[b + k];
      vy[k] = zy * f_sv + py29[b + k];
    }
  };
  // one vehicle's (candidate indicator, beta.z, lateral) for every sample (Forward._one_vehicle)
  auto one_vehicle = [&](const float* veh, float* cand, float* z, float* lat) {
    float *px = buf.data(), *py = px + K, *pp = py + K, *wx = pp + K, *wy = wx + K, *t1 = wy + K, *t2 = t1 + K,
          *ap = t2 + K;
    // raw pointers and the vehicle's numbers as locals: the loop vectorises
    const float *X = xx.data(), *Y = xy.data(), *VX = vx.data(), *VY = vy.data();
    const float h0 = veh[0], h1 = veh[1], h2 = veh[2], h3 = veh[3], h4 = veh[4], h5 = veh[5], h6 = veh[6],
                h7 = veh[7], ln = l_neg, um = u_max;
#pragma GCC ivdep
    for (int64_t k = 0; k < K; ++k) {
      float rx = X[k] - h0, ry = Y[k] - h1;
      float par = std::fma(ry, h5, rx * h4);
      float lt = std::fma(ry, h7, rx * h6);
      float vn = std::fma(VY[k], h7, VX[k] * h6);
      bool in = par >= ln && std::fabs(lt) <= um && ((lt * vn < 0.0f) || (lt == 0.0f));
      cand[k] = in ? 1.0f : 0.0f;
      lat[k] = lt;
      px[k] = rx;
      py[k] = ry;
      pp[k] = std::fma(ry, ry, rx * rx);
      wx[k] = VX[k] - h2;
      wy[k] = VY[k] - h3;
    }
    risk.logit(px, py, pp, wx, wy, static_cast<int>(K), z, t1, t2, ap);
  };

  for (int64_t w = 0; w < Bw; ++w) {
    if (kind[w] == 1) {                       // step_single: yield iff in R_t and thr > beta.z
      state(w);
      const float* veh = tab + ((w * n_pred + j) * V + slot[w]) * 8;
      float *px = buf.data(), *py = px + K, *pp = py + K, *wx = pp + K, *wy = wx + K, *t1 = wy + K,
            *t2 = t1 + K, *ap = t2 + K;
      // every sample's candidate test and pair terms (vectorised), then the candidates packed in order
      float *qx = c0.data(), *qy = c1.data(), *ql = z1.data(), *qc = lat1.data();
#pragma GCC ivdep
      for (int64_t k = 0; k < K; ++k) {
        float rx = xx[k] - veh[0], ry = xy[k] - veh[1];
        float lt = std::fma(ry, veh[7], rx * veh[6]);
        float par = std::fma(ry, veh[5], rx * veh[4]);
        float vn = std::fma(vy[k], veh[7], vx[k] * veh[6]);
        qc[k] = (par >= l_neg && std::fabs(lt) <= u_max && ((lt * vn < 0.0f) || (lt == 0.0f))) ? 1.0f : 0.0f;
        qx[k] = rx;
        qy[k] = ry;
        ql[k] = lt;
      }
      int n = 0;
      for (int64_t k = 0; k < K; ++k) {
        if (qc[k] != 0.0f) {
          const float rx = qx[k], ry = qy[k];
          idx[n] = static_cast<int>(k);
          px[n] = rx;
          py[n] = ry;
          pp[n] = std::fma(ry, ry, rx * rx);
          wx[n] = vx[k] - veh[2];
          wy[n] = vy[k] - veh[3];
          lat0[n] = ql[k];
          ++n;
        }
      }
      if (n == 0) continue;
      risk.logit(px, py, pp, wx, wy, n, z0.data(), t1, t2, ap);
      const int64_t o = kp[w];
      for (int i = 0; i < n; ++i) {
        int64_t k = idx[i];
        if (a_thr[o + k] > z0[i]) ys.push_back({w, k, lat0[i], vx[k], vy[k]});
      }
    } else if (kind[w] == 2) {                // step_pair: the two-candidate mixture by inverse CDF
      state(w);
      const float* base = tab + (w * n_pred + j) * V * 8;
      one_vehicle(base, c0.data(), z0.data(), lat0.data());
      one_vehicle(base + 8, c1.data(), z1.data(), lat1.data());
      float *e0 = buf.data(), *e1 = e0 + K;
      for (int64_t k = 0; k < K; ++k) {
        float m = std::min(z0[k], z1[k]);
        e0[k] = m - z0[k];
        e1[k] = m - z1[k];
      }
      vexp(e0, static_cast<int>(K));
      vexp(e1, static_cast<int>(K));
      const int64_t o = kp[w];
      float *s0 = e1 + K, *s1 = s0 + K;       // sigmoid(-z0), sigmoid(-z1): buf's free rows
      for (int64_t k = 0; k < K; ++k) {
        z0[k] = -z0[k];
        z1[k] = -z1[k];
      }
      sigmoid_row(z0.data(), s0, pair_rank * K, K, n_pair_el);
      sigmoid_row(z1.data(), s1, pair_rank * K, K, n_pair_el);
      for (int64_t k = 0; k < K; ++k) {
        float a0 = e0[k] * c0[k], a1 = e1[k] * c1[k];
        float tot = std::max(a0 + a1, 1e-30f);
        float w0 = (a0 / tot) * s0[k];
        float w1 = (a1 / tot) * s1[k];
        float uu = a_uni[o + k];
        bool y0 = w0 > uu;
        bool y1 = (w0 + w1 > uu) && !y0;
        if (y0) y0s.push_back({w, k, lat0[k], vx[k], vy[k]});
        if (y1) y1s.push_back({w, k, lat1[k], vx[k], vy[k]});
      }
      ++pair_rank;
    }
  }
  // Forward.apply per call, in torch's order: x_t gets dt (g - 1) v_{t-1} less than free; rcorr grows by the
  // call's largest |delta| per window
  const int64_t Y = static_cast<int64_t>(ys.size() + y0s.size() + y1s.size());
  at::Tensor yw = torch::empty({Y}, torch::kInt64), yk = torch::empty({Y}, torch::kInt64);
  at::Tensor dd = torch::empty({Y, 2}, torch::kFloat32);
  int64_t* pw = yw.data_ptr<int64_t>();
  int64_t* pk = yk.data_ptr<int64_t>();
  float* pd = dd.data_ptr<float>();
  int64_t q = 0;
  std::vector<float> step_max(Bw, 0.0f), hx, hy, hh;
  for (const std::vector<Yield>* call : {&ys, &y0s, &y1s}) {
    const int64_t n = static_cast<int64_t>(call->size());
    if (n == 0) continue;
    std::fill(step_max.begin(), step_max.end(), 0.0f);
    hx.resize(n);
    hy.resize(n);
    for (int64_t i = 0; i < n; ++i) {
      const Yield& y = (*call)[i];
      float g = influence(y.lat, up, n_u, ustep);
      float a = f_dt * (g - 1.0f);
      hx[i] = a * y.vx;
      hy[i] = a * y.vy;
    }
    hypot_call(hx.data(), hy.data(), hh, n);       // |delta| of the call at once (torch.hypot's vector/tail split)
    for (int64_t i = 0; i < n; ++i) {
      const Yield& y = (*call)[i];
      const float ddx = hx[i], ddy = hy[i];
      pcx[y.w * K + y.k] += ddx;
      pcy[y.w * K + y.k] += ddy;
      step_max[y.w] = std::max(step_max[y.w], hh[i]);
      pw[q] = y.w;
      pk[q] = y.k;
      pd[2 * q] = ddx;
      pd[2 * q + 1] = ddy;
      ++q;
    }
    for (int64_t w = 0; w < Bw; ++w) rc[w] += step_max[w];
  }
  at::Tensor m = torch::empty({static_cast<int64_t>(multi.size())}, torch::kInt64);
  std::copy(multi.begin(), multi.end(), m.data_ptr<int64_t>());
  at::Tensor counts = torch::empty({2}, torch::kInt64);
  counts.data_ptr<int64_t>()[0] = steps;
  counts.data_ptr<int64_t>()[1] = (n_single + n_pair) * K;
  return {m, yw, yk, dd, counts};
}

// weights._single_log_ratio for one block of P (window, step) pairs with one candidate slot each, the draws'
// velocities gathered here (BankDraws / ClassDraws.at: dev[t dev_stride + dev_row[b, k] row_stride] (+ rel.flat[t
// rel_stride + mean_row[b, k]]) + vm[pair]), and logr[b] += the pair's log ratio in the pairs' order (index_add_).
// pr [P] flat pair b n + t, sl [P] slot; rel, vel, nrm [B n, V, 2], lat [B n, V]; dx, vm [B n, 2]; logr [B, K] in
// place. c: dt, sigma_x^2, u_max, bias, scale, shift, far, eps_v, floor, nb. Returns (cand [P, K, 1], yield [P, K])
// with ``decide``, else two empty tensors.
std::vector<at::Tensor> single_log_ratio(
    at::Tensor pr, at::Tensor sl, int64_t n, at::Tensor rel, at::Tensor vel, at::Tensor nrm, at::Tensor lat,
    at::Tensor dx, at::Tensor vm, at::Tensor dev_x, at::Tensor dev_y, int64_t dev_stride, int64_t row_stride,
    at::Tensor dev_row,
    at::Tensor rel_x, at::Tensor rel_y, int64_t rel_stride, at::Tensor mean_row, at::Tensor logr, at::Tensor grid,
    at::Tensor u, std::vector<double> c, bool decide) {
  const int64_t P = pr.size(0), K = logr.size(1), V = lat.size(1);
  const double dt = c[0], sx2 = c[1];
  const Risk risk = risk_at(grid.data_ptr<float>(), c, 3);
  const float* up = u.data_ptr<float>();
  const int n_u = static_cast<int>(u.size(0));
  const float ustep = static_cast<float>((c[2] - 0.0) / (n_u - 1));
  const float f_dt = static_cast<float>(dt), f_sx2 = static_cast<float>(sx2), f_dt2 = static_cast<float>(dt * dt);
  const float f_2sx2 = static_cast<float>(2 * sx2);
  const int64_t *ppr = pr.data_ptr<int64_t>(), *psl = sl.data_ptr<int64_t>();
  const float *prel = rel.data_ptr<float>(), *pvel = vel.data_ptr<float>(), *pnrm = nrm.data_ptr<float>();
  const float *plat = lat.data_ptr<float>(), *pdx = dx.data_ptr<float>(), *pvm = vm.data_ptr<float>();
  const float *tdx = dev_x.data_ptr<float>(), *tdy = dev_y.data_ptr<float>();
  const int64_t* drow = dev_row.data_ptr<int64_t>();
  const bool has_rel = rel_x.numel() > 0;
  const float* trx = has_rel ? rel_x.data_ptr<float>() : nullptr;
  const float* try_ = has_rel ? rel_y.data_ptr<float>() : nullptr;
  const int64_t* mrow = has_rel ? mean_row.data_ptr<int64_t>() : nullptr;
  float* plr = logr.data_ptr<float>();
  at::Tensor cand_t = decide ? torch::empty({P, K, 1}, torch::kFloat32) : torch::empty({0}, torch::kFloat32);
  at::Tensor yld_t = decide ? torch::empty({P, K}, torch::kFloat32) : torch::empty({0}, torch::kFloat32);
  float* pc = decide ? cand_t.data_ptr<float>() : nullptr;
  float* py_out = decide ? yld_t.data_ptr<float>() : nullptr;
  std::vector<float> buf(15 * K);          // raw pointers into one buffer: the loops below vectorise
  float *px = buf.data(), *py = px + K, *pp = py + K, *wx = pp + K, *wy = wx + K, *z = wy + K, *t1 = z + K,
        *t2 = t1 + K, *ap = t2 + K, *x = ap + K, *vx = x + K, *vy = vx + K, *cd = vy + K, *e1 = cd + K,
        *e2 = e1 + K;
  const int64_t n_el = P * K;
  for (int64_t q = 0; q < P; ++q) {
    const int64_t r = ppr[q], b = r / n, t = r % n, i = psl[q];
    const float rx = prel[(r * V + i) * 2], ry = prel[(r * V + i) * 2 + 1];
    const float yvx = pvel[(r * V + i) * 2], yvy = pvel[(r * V + i) * 2 + 1];
    const float nx = pnrm[(r * V + i) * 2], ny = pnrm[(r * V + i) * 2 + 1];
    const float la = plat[r * V + i];
    const float sgn = la > 0.0f ? 1.0f : (la < 0.0f ? -1.0f : 0.0f);
    const float on_line = 1.0f - std::fabs(sgn);
    const float fu = influence(la, up, n_u, ustep);
    const float a1 = (f_dt * (fu - 1.0f)) / f_sx2;
    const float a2 = (f_dt2 * (1.0f - fu * fu)) / f_2sx2;
    const float ppv = rx * rx + ry * ry;
    const float dxx = pdx[r * 2], dxy = pdx[r * 2 + 1], vmx = pvm[r * 2], vmy = pvm[r * 2 + 1];
    for (int64_t k = 0; k < K; ++k) {        // the draws' gather (scalar), then the arithmetic (vectorised)
      const int64_t dr = t * dev_stride + drow[b * K + k] * row_stride;
      float ux = tdx[dr], uy = tdy[dr];
      if (has_rel) {
        const int64_t mr = t * rel_stride + mrow[b * K + k];
        ux = ux + trx[mr];
        uy = uy + try_[mr];
      }
      vx[k] = ux + vmx;
      vy[k] = uy + vmy;
    }
#pragma GCC ivdep
    for (int64_t k = 0; k < K; ++k) {
      float vn = std::fma(vy[k], ny, vx[k] * nx);
      float s = -(vn * sgn);
      float sg = s > 0.0f ? 1.0f : (s < 0.0f ? -1.0f : 0.0f);
      cd[k] = std::min(1.0f, std::max(sg + on_line, 0.0f));
      px[k] = rx;
      py[k] = ry;
      pp[k] = ppv;
      wx[k] = vx[k] - yvx;
      wy[k] = vy[k] - yvy;
    }
    risk.logit(px, py, pp, wx, wy, static_cast<int>(K), z, t1, t2, ap);
#pragma GCC ivdep
    for (int64_t k = 0; k < K; ++k) {
      float delta = std::fma(vy[k], dxy, vx[k] * dxx) * a1;
      delta = std::fma(std::fma(vy[k], vy[k], vx[k] * vx[k]), a2, delta);
      float zn = -z[k];
      x[k] = delta * cd[k] + zn;
      z[k] = zn;
      e1[k] = -std::fabs(x[k]);
      e2[k] = -std::fabs(zn);
    }
    // softplus(a) = log(1 + e^-|a|) + max(a, 0) (kernel.softplus): exp_, + 1, log_ as torch's (MKL's VML)
    vexp(e1, static_cast<int>(K));
    vexp(e2, static_cast<int>(K));
    for (int64_t k = 0; k < K; ++k) {
      e1[k] = e1[k] + 1.0f;
      e2[k] = e2[k] + 1.0f;
    }
    vln(e1, static_cast<int>(K));
    vln(e2, static_cast<int>(K));
    float* lr_row = plr + b * K;
    for (int64_t k = 0; k < K; ++k) {
      float sp1 = e1[k] + std::max(x[k], 0.0f), sp2 = e2[k] + std::max(z[k], 0.0f);
      lr_row[k] += sp1 - sp2;
    }
    if (decide) {
      float* yrow = py_out + q * K;
      sigmoid_row(x, yrow, q * K, K, n_el);
      for (int64_t k = 0; k < K; ++k) {
        pc[q * K + k] = cd[k];
        yrow[k] = yrow[k] * cd[k];
      }
    }
  }
  return {cand_t, yld_t};
}

// forward.radii: R0[j, w] = max_k fma(dv[w, k], jdt[j], (nccz[key_w + k, j] s[w, k]) dt) + margin and
// Rv[w, j] = max_k (ncz[key_w + k, j] s[w, k] + dv[w, k]) + margin. ncz, nccz [2M, n_pred]; key [Bw]; dv, s [Bw, K];
// jdt [n_pred]. Returns (R0 [n_pred, Bw], Rv [Bw, n_pred]).
std::vector<at::Tensor> radii(at::Tensor ncz, at::Tensor nccz, at::Tensor key, at::Tensor dv, at::Tensor s,
                              at::Tensor jdt, double dt, double margin) {
  const int64_t Bw = dv.size(0), K = dv.size(1), n_pred = ncz.size(1);
  at::Tensor R0 = torch::empty({n_pred, Bw}, torch::kFloat32), Rv = torch::empty({Bw, n_pred}, torch::kFloat32);
  const float *pz = ncz.data_ptr<float>(), *pzz = nccz.data_ptr<float>(), *pd = dv.data_ptr<float>();
  const float *ps = s.data_ptr<float>(), *pj = jdt.data_ptr<float>();
  const int64_t* pk = key.data_ptr<int64_t>();
  float *r0 = R0.data_ptr<float>(), *rv = Rv.data_ptr<float>();
  const float f_dt = static_cast<float>(dt), f_m = static_cast<float>(margin);
  const float ninf = -std::numeric_limits<float>::infinity();
  std::vector<float> m0(n_pred), mv(n_pred);
  for (int64_t w = 0; w < Bw; ++w) {
    std::fill(m0.begin(), m0.end(), ninf);
    std::fill(mv.begin(), mv.end(), ninf);
    for (int64_t k = 0; k < K; ++k) {
      const float d = pd[w * K + k], sk = ps[w * K + k];
      const float *rz = pz + (pk[w] + k) * n_pred, *rzz = pzz + (pk[w] + k) * n_pred;
      for (int64_t j = 0; j < n_pred; ++j) {
        m0[j] = std::max(m0[j], std::fma(d, pj[j], (rzz[j] * sk) * f_dt));
        mv[j] = std::max(mv[j], rz[j] * sk + d);
      }
    }
    for (int64_t j = 0; j < n_pred; ++j) {
      r0[j * Bw + w] = m0[j] + f_m;
      rv[w * n_pred + j] = mv[j] + f_m;
    }
  }
  return {R0, Rv};
}

// the pieces, for tests/test_kernels.py to compare with torch's ops
at::Tensor t_log10(at::Tensor a) {
  at::Tensor o = a.clone();
  vlog10(o.data_ptr<float>(), static_cast<int>(o.numel()));
  return o;
}

at::Tensor t_exp(at::Tensor a) {
  at::Tensor o = a.clone();
  vexp(o.data_ptr<float>(), static_cast<int>(o.numel()));
  return o;
}

at::Tensor t_sigmoid(at::Tensor a) {
  at::Tensor o = a.clone();
  float* p = o.data_ptr<float>();
  const int64_t n = o.numel();
  std::vector<float> in(p, p + n);
  for (int64_t a = 0; a < n; a += 100) sigmoid_row(in.data() + a, p + a, a, std::min<int64_t>(100, n - a), n);
  return o;
}

at::Tensor t_hypot(at::Tensor a, at::Tensor b) {
  at::Tensor o = a.clone();
  float* p = o.data_ptr<float>();
  const float* q = b.data_ptr<float>();
  std::vector<float> out;
  hypot_call(p, q, out, o.numel());
  std::copy(out.begin(), out.end(), p);
  return o;
}

at::Tensor t_influence(at::Tensor lat, at::Tensor u, double u_max) {
  at::Tensor o = lat.clone();
  float* p = o.data_ptr<float>();
  const int n_u = static_cast<int>(u.size(0));
  const float step = static_cast<float>((u_max - 0.0) / (n_u - 1));
  for (int64_t i = 0; i < o.numel(); ++i) p[i] = influence(p[i], u.data_ptr<float>(), n_u, step);
  return o;
}

// Risk.logit of n pairs; c: bias, scale, shift, far, eps_v, floor, nb
at::Tensor t_logit(at::Tensor px, at::Tensor py, at::Tensor pp, at::Tensor wx, at::Tensor wy, at::Tensor grid,
                   std::vector<double> c) {
  const int n = static_cast<int>(px.numel());
  const Risk risk = risk_at(grid.data_ptr<float>(), c, 0);
  at::Tensor z = torch::empty({n}, torch::kFloat32);
  std::vector<float> t1(n), t2(n), ap(n);
  risk.logit(px.data_ptr<float>(), py.data_ptr<float>(), pp.data_ptr<float>(), wx.data_ptr<float>(),
             wy.data_ptr<float>(), n, z.data_ptr<float>(), t1.data(), t2.data(), ap.data());
  return z;
}

std::string capability() {       // the vector ISA this file was built for (checked against torch's at load)
#if defined(CPU_CAPABILITY_AVX512)
  return "AVX512";
#elif defined(CPU_CAPABILITY_AVX2)
  return "AVX2";
#else
  return "DEFAULT";
#endif
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward_step", &forward_step, "one free step of Forward.run (fast kernel)");
  m.def("radii", &radii, "forward.radii");
  m.def("assemble", &assemble, "forward's samples from the free paths, v_29 and the yield corrections");
  m.def("single_log_ratio", &single_log_ratio, "weights._single_log_ratio of one block, accumulated");
  m.def("sum_sq_increments", &sum_sq_increments, "ClassDraws.sum_sq_increments");
  m.def("thresholds", &thresholds, "Forward.__init__'s skip-test thresholds");
  m.def("reduce_block", &reduce_block, "decisions.reduce_decisions of one block, in place");
  m.def("pair_tables", &pair_tables, "observed_log_ratio's pair-major tables and skip test");
  m.def("class_offsets", &class_offsets, "weights.mixture_draws' class offsets, bound and increments");
  m.def("capability", &capability, "the CPU capability built for");
  m.def("log10", &t_log10);
  m.def("exp", &t_exp);
  m.def("sigmoid", &t_sigmoid);
  m.def("hypot", &t_hypot);
  m.def("influence", &t_influence);
  m.def("logit", &t_logit);
}
