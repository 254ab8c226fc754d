// The forward's assembly of the samples and the scale posterior's sums of squared increments (built with fused.cpp
// into one module; see fused.cpp's header for how equality with torch is kept: -ffp-contract=off, the same
// roundings in the same order).
#include "steps.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <type_traits>

namespace {

// The yield corrections of the fused forward grouped by sample, each sample's in the calls' order (what
// forward.yield_jumps' index_add_ sums in order): idx[c] [Y_c] flat sample b K + k and val[c] [Y_c, 2] float32 of
// call c, at step step[c].
struct Corrections {
  std::vector<int64_t> start;     // [n + 1] sample i's entries are start[i] .. start[i + 1] - 1
  std::vector<int32_t> step;
  std::vector<float> val;         // [2 entries]

  Corrections(const std::vector<at::Tensor>& idx, const std::vector<int64_t>& steps,
              const std::vector<at::Tensor>& vals, int64_t n) : start(n + 1, 0) {
    for (const at::Tensor& t : idx) {
      const int64_t* p = t.data_ptr<int64_t>();
      for (int64_t i = 0; i < t.numel(); ++i) ++start[p[i] + 1];
    }
    for (int64_t i = 0; i < n; ++i) start[i + 1] += start[i];
    step.resize(start[n]);
    val.resize(2 * start[n]);
    std::vector<int64_t> fill(start.begin(), start.end() - 1);
    for (size_t c = 0; c < idx.size(); ++c) {      // stable: the calls in order, each call's entries in order
      const int64_t* p = idx[c].data_ptr<int64_t>();
      const float* v = vals[c].data_ptr<float>();
      for (int64_t i = 0; i < idx[c].numel(); ++i) {
        const int64_t e = fill[p[i]]++;
        step[e] = static_cast<int32_t>(steps[c]);
        val[2 * e] = v[2 * i];
        val[2 * e + 1] = v[2 * i + 1];
      }
    }
  }
};

}  // namespace

// forward's assembly of the samples (random walk, no transient or drift) with forward.yield_jumps folded in: for
// window b, sample k, step s, axis a, rel = path[key_b + k][2 s + a] (x s[b, k]) + v29[b, k, a] A[s] (float32,
// rounded as torch's mul_ and addmm_), out = (double) rel + origin[b, a] + jump[s, a], written as out's dtype
// (float32: rounded once). jump (a sample that yielded): its corrections summed per step in float32 in the calls'
// order (index_add_), then over the steps with a double accumulator rounded to float32 at each step (torch's
// cumsum of float32), as double. path [2M, 2 n_pred]; key [B]; scale [B, K] or empty; v29 [B, K, 2]; A [n_pred];
// origin [B, 2] float64; idx, step, val: the corrections (``Corrections``); out [B, K, n_pred, 2].
void assemble(at::Tensor path, at::Tensor key, at::Tensor scale, at::Tensor v29, at::Tensor A, at::Tensor origin,
              std::vector<at::Tensor> idx, std::vector<int64_t> step, std::vector<at::Tensor> val, at::Tensor out) {
  const int64_t B = v29.size(0), K = v29.size(1), n_pred = A.size(0), W2 = 2 * n_pred;
  const float *pp = path.data_ptr<float>(), *pv = v29.data_ptr<float>(), *pa = A.data_ptr<float>();
  const float* ps = scale.numel() ? scale.data_ptr<float>() : nullptr;
  const int64_t* pk = key.data_ptr<int64_t>();
  const double* po = origin.data_ptr<double>();
  const Corrections corr(idx, step, val, B * K);
  const bool f32 = out.scalar_type() == torch::kFloat32;
  float* o32 = f32 ? out.data_ptr<float>() : nullptr;
  double* o64 = f32 ? nullptr : out.data_ptr<double>();
  std::vector<double> row(W2);
  std::vector<float> bin(W2);
  for (int64_t b = 0; b < B; ++b) {
    const double ox = po[2 * b], oy = po[2 * b + 1];
    for (int64_t k = 0; k < K; ++k) {
      const int64_t i = b * K + k;
      const float* pr = pp + (pk[b] + k) * W2;
      const float sk = ps ? ps[i] : 1.0f, vx = pv[2 * i], vy = pv[2 * i + 1];
      for (int64_t t = 0; t < n_pred; ++t) {
        float rx = pr[2 * t], ry = pr[2 * t + 1];
        if (ps) {
          rx = rx * sk;
          ry = ry * sk;
        }
        rx = rx + vx * pa[t];
        ry = ry + vy * pa[t];
        row[2 * t] = static_cast<double>(rx) + ox;
        row[2 * t + 1] = static_cast<double>(ry) + oy;
      }
      if (corr.start[i + 1] > corr.start[i]) {
        std::fill(bin.begin(), bin.end(), 0.0f);
        for (int64_t e = corr.start[i]; e < corr.start[i + 1]; ++e) {
          float* d = bin.data() + 2 * corr.step[e];
          d[0] = d[0] + corr.val[2 * e];
          d[1] = d[1] + corr.val[2 * e + 1];
        }
        double ax = 0.0, ay = 0.0;
        for (int64_t t = 0; t < n_pred; ++t) {
          ax += static_cast<double>(bin[2 * t]);
          ay += static_cast<double>(bin[2 * t + 1]);
          row[2 * t] = row[2 * t] + static_cast<double>(static_cast<float>(ax));
          row[2 * t + 1] = row[2 * t + 1] + static_cast<double>(static_cast<float>(ay));
        }
      }
      if (f32) {
        float* dst = o32 + i * W2;
        for (int64_t c = 0; c < W2; ++c) dst[c] = static_cast<float>(row[c]);
      } else {
        std::copy(row.begin(), row.end(), o64 + i * W2);
      }
    }
  }
}

namespace {

// torch.sum of a contiguous row x[0..L) on one thread, in torch's order (SumKernel's vectorized_inner_sum with LN-lane
// AVX2 vectors, torch's dispatch for sum here; no cascade level below 16 rows of vectors): four partial sums of
// vectors 0..3, 4..7, .. in rows of four, the vectors past the last whole row added to the first, the other three
// then added to it in order; the scalar tail summed from 0, then the first's lanes in order. LN: 8 for float32
// (sum_sq_increments, L < 64), 4 for float64 (reduce_block, L < 256).
template <typename T, int LN>
T torch_row_sum(const T* x, int64_t L) {
  constexpr int ILP = 4;
  const int64_t nv = L / LN, rows = nv / ILP;
  T ps[ILP][LN] = {};
  for (int64_t i = 0; i < rows; ++i)
    for (int k = 0; k < ILP; ++k)
      for (int l = 0; l < LN; ++l) ps[k][l] = ps[k][l] + x[(i * ILP + k) * LN + l];
  for (int64_t v = rows * ILP; v < nv; ++v)
    for (int l = 0; l < LN; ++l) ps[0][l] = ps[0][l] + x[v * LN + l];
  for (int k = 1; k < ILP; ++k)
    for (int l = 0; l < LN; ++l) ps[0][l] = ps[0][l] + ps[k][l];
  T acc = 0;
  for (int64_t c = nv * LN; c < L; ++c) acc = acc + x[c];
  for (int l = 0; l < LN; ++l) acc = acc + ps[0][l];
  return acc;
}

}  // namespace

// ClassDraws.sum_sq_increments: for draw i, inc = diff[dev_row[i]] + rel_diff[mean_row[i]] (float32), then
// torch.sum(inc * inc, -1) in torch's order for a float32 row of L < 64 (torch_row_sum, 8 lanes). diff [JM, L], rel_diff [JB, L];
// dev_row, mean_row [N] int64. Returns [N] float32.
at::Tensor sum_sq_increments(at::Tensor diff, at::Tensor rel_diff, at::Tensor dev_row, at::Tensor mean_row) {
  constexpr int LN = 8, ILP = 4;
  const int64_t N = dev_row.numel(), L = diff.size(1);
  TORCH_CHECK(L < 2 * LN * ILP && L >= LN * ILP, "sum_sq_increments: rows of 32 .. 63 elements only");
  const float *pd = diff.data_ptr<float>(), *pr = rel_diff.data_ptr<float>();
  const int64_t *di = dev_row.data_ptr<int64_t>(), *mi = mean_row.data_ptr<int64_t>();
  at::Tensor out = torch::empty({N}, torch::kFloat32);
  float* po = out.data_ptr<float>();
  std::vector<float> sq(L);
  for (int64_t i = 0; i < N; ++i) {
    const float *a = pd + di[i] * L, *b = pr + mi[i] * L;
    for (int64_t c = 0; c < L; ++c) {
      const float x = a[c] + b[c];
      sq[c] = x * x;
    }
    po[i] = torch_row_sum<float, LN>(sq.data(), L);
  }
  return out;
}

namespace {

float maximum(float a, float b) {      // torch.maximum: NaN if either is (its ties are only compared, never stored)
  return (a != a || b != b) ? std::numeric_limits<float>::quiet_NaN() : std::max(a, b);
}

}  // namespace

// Forward.__init__'s skip-test thresholds (float32, op for op as its torch code): for window w, vehicle i, step j,
// c = dt j E[v_29] - y (the ball's centre minus the vehicle), par = c . h, lat = c . n, vn = E[v_29] . n,
// need = max(-l - par, |lat| - u_max), tw = -inf if sign(lat) vn < Rv[w, j] else |lat|, thresh = max(need, tw)
// where ok, else inf; and the vehicle table (y, yv, h, n of each window, step and vehicle: 8 numbers, copied).
// y, yv, h, nrm [Bw, V, n_pred, 2]; vc [Bw, 2]; ok [Bw, V, n_pred] bool; Rv [Bw, n_pred].
// Returns (thresh [n_pred, Bw, V], table [Bw n_pred V, 8]).
std::vector<at::Tensor> thresholds(at::Tensor y, at::Tensor yv, at::Tensor h, at::Tensor nrm, at::Tensor vc,
                                   at::Tensor ok, at::Tensor Rv, double dt, double l, double u_max) {
  const int64_t Bw = y.size(0), V = y.size(1), n_pred = y.size(2);
  at::Tensor out = torch::empty({n_pred, Bw, V}, torch::kFloat32);
  at::Tensor table = torch::empty({Bw * n_pred * V, 8}, torch::kFloat32);
  float* pt = table.data_ptr<float>();
  const float* pyv = yv.data_ptr<float>();
  const float *py = y.data_ptr<float>(), *ph = h.data_ptr<float>(), *pn = nrm.data_ptr<float>();
  const float *pv = vc.data_ptr<float>(), *pr = Rv.data_ptr<float>();
  const bool* pok = ok.data_ptr<bool>();
  float* po = out.data_ptr<float>();
  const float f_dt = static_cast<float>(dt), neg_l = static_cast<float>(-l), um = static_cast<float>(u_max);
  const float inf = std::numeric_limits<float>::infinity();
  for (int64_t w = 0; w < Bw; ++w) {
    const float vx = pv[2 * w], vy = pv[2 * w + 1];
    for (int64_t i = 0; i < V; ++i) {
      const int64_t row = (w * V + i) * n_pred;
      for (int64_t j = 0; j < n_pred; ++j) {
        const int64_t e = row + j;
        const float jdt = f_dt * static_cast<float>(j);
        const float cxx = jdt * vx - py[2 * e], cxy = jdt * vy - py[2 * e + 1];
        const float hx = ph[2 * e], hy = ph[2 * e + 1], nx = pn[2 * e], ny = pn[2 * e + 1];
        const float par = cxx * hx + cxy * hy;
        const float lat = cxx * nx + cxy * ny;
        const float vn = vx * nx + vy * ny;
        const float alat = std::fabs(lat);
        const float need = maximum(neg_l - par, alat - um);
        const float sg = static_cast<float>((0.0f < lat) - (lat < 0.0f));
        const float tw = sg * vn < pr[w * n_pred + j] ? -inf : alat;
        po[(j * Bw + w) * V + i] = pok[e] ? maximum(need, tw) : inf;
        float* t = pt + ((w * n_pred + j) * V + i) * 8;
        t[0] = py[2 * e];
        t[1] = py[2 * e + 1];
        t[2] = pyv[2 * e];
        t[3] = pyv[2 * e + 1];
        t[4] = hx;
        t[5] = hy;
        t[6] = nx;
        t[7] = ny;
      }
    }
  }
  return {out, table};
}

namespace {

template <typename T, int64_t g>     // g a constant: the per-draw loop vectorises
void reduce_block_impl(const int64_t* pb, const int64_t* pt, const int64_t* psl, const T* pa, const T* py,
                       const double* pw, int64_t P, int64_t K, int64_t n, int64_t V, double* p_att,
                       double* p_none, double* p_yield) {
  // GROUP pairs at a time: their g attention sums are independent chains, interleaved over k (one chain is
  // bound by the add's latency); each chain still adds its K terms in k order
  constexpr int64_t GROUP = 8;
  std::vector<double> none(K), yield(K), q(GROUP * g * K), acc(GROUP * g);
  std::vector<const double*> wrow(GROUP * g);
  for (int64_t p0 = 0; p0 < P; p0 += GROUP) {
    const int64_t np = std::min(GROUP, P - p0);
    for (int64_t l = 0; l < np; ++l) {
      const int64_t p = p0 + l;
      const double* __restrict__ w = pw + pb[p] * K;
      const T* __restrict__ a = pa + p * K * g;
      const T* __restrict__ yp = py + p * K;
      double* __restrict__ qp = q.data() + l * g * K;
      double *__restrict__ pn = none.data(), *__restrict__ pyl = yield.data();
      for (int64_t k = 0; k < K; ++k) {
        double total = 0.0;
        for (int64_t i = 0; i < g; ++i) total = total + static_cast<double>(a[k * g + i]);
        for (int e = 0; e < 4; ++e) total = total + 0.0;       // the four empty vector lanes of a row of g < 4
        const bool some = total > 0;
        const double norm = some ? total : 1.0;
        for (int64_t i = 0; i < g; ++i) qp[i * K + k] = static_cast<double>(a[k * g + i]) / norm;
        pn[k] = w[k] * (1.0 - (some ? 1.0 : 0.0));
        pyl[k] = w[k] * static_cast<double>(yp[k]) / norm;
      }
      const int64_t bt = pb[p] * n + pt[p];
      p_none[bt] = torch_row_sum<double, 4>(none.data(), K);
      p_yield[bt] = torch_row_sum<double, 4>(yield.data(), K);
      for (int64_t i = 0; i < g; ++i) wrow[l * g + i] = w;
    }
    const int64_t nc = np * g;
    for (int64_t c = 0; c < nc; ++c) acc[c] = 0.0;
    for (int64_t k = 0; k < K; ++k)
      for (int64_t c = 0; c < nc; ++c) acc[c] = acc[c] + wrow[c][k] * q[c * K + k];
    for (int64_t l = 0; l < np; ++l) {
      const int64_t p = p0 + l, bt = pb[p] * n + pt[p];
      for (int64_t i = 0; i < g; ++i) p_att[bt * V + psl[p * g + i]] = acc[l * g + i];
    }
  }
}

}  // namespace

// reduce_decisions of one block of Responsibilities (float64, op for op as its torch code, written in place): for
// pair p (window b[p], step t[p], slots slot[p, :g]) and draw k, total = sum_i att[p, k, i] (torch.sum of a row of
// g < 4: from 0, then the empty lanes), norm = total where total > 0 else 1; p_att[b, t, slot_i] = sum_k w[b, k]
// (att[p, k, i] / norm) from 0 in k order (einsum's bmm: torch's naive kernel below 400 multiply-adds, one
// accumulator); p_none = sum_k w (1 - [total > 0]) and p_yield = sum_k (w yld) / norm in torch.sum's order
// (torch_row_sum). att [P, K, g], yld [P, K] float32 or float64; w [B, K], p_att [B, n, V], p_none, p_yield [B, n]
// float64; b, t [P], slot [P, g] int64.
void reduce_block(at::Tensor b, at::Tensor t, at::Tensor slot, at::Tensor att, at::Tensor yld, at::Tensor w,
                  at::Tensor p_att, at::Tensor p_none, at::Tensor p_yield) {
  const int64_t P = att.size(0), K = att.size(1), g = att.size(2), n = p_att.size(1), V = p_att.size(2);
  TORCH_CHECK(g * K < 400 && K < 256 && g < 4, "reduce_block: g K < 400, K < 256 and g < 4 only");
  TORCH_CHECK(att.scalar_type() == yld.scalar_type(), "reduce_block: att and yld of one dtype");
  const int64_t *pb = b.data_ptr<int64_t>(), *pt = t.data_ptr<int64_t>(), *ps = slot.data_ptr<int64_t>();
  double *pa = p_att.data_ptr<double>(), *pn = p_none.data_ptr<double>(), *py = p_yield.data_ptr<double>();
  const double* pw = w.data_ptr<double>();
  auto run = [&](auto* a, auto* y) {
    using T = std::remove_const_t<std::remove_pointer_t<decltype(a)>>;
    if (g == 1)
      reduce_block_impl<T, 1>(pb, pt, ps, a, y, pw, P, K, n, V, pa, pn, py);
    else if (g == 2)
      reduce_block_impl<T, 2>(pb, pt, ps, a, y, pw, P, K, n, V, pa, pn, py);
    else
      reduce_block_impl<T, 3>(pb, pt, ps, a, y, pw, P, K, n, V, pa, pn, py);
  };
  if (att.scalar_type() == at::kFloat)
    run(att.data_ptr<float>(), yld.data_ptr<float>());
  else
    run(att.data_ptr<double>(), yld.data_ptr<double>());
}

// weights.mixture_draws' class offsets (op for op as its torch code): rel64 = means - centre; rel [2, T, J B] float32,
// window b of class j at column j B + b (the rounding permuted copy); bound [B, T] float64 = max_j of
// (frac[j, b] > 0 ? |rel64[j, b, t]| + max_dev[j, t] : 0), |.| as torch.linalg.vector_norm over a last dim of 2
// (sqrt(fma(y, y, x x)): its reduction's multiply-add); inc [J B, 2 (T - 1)] float32 = the means' increments,
// rounded. means [J, B, T, 2], centre [B, T, 2], frac [J, B], max_dev [J, T] float64. Returns (rel, bound, inc).
std::vector<at::Tensor> class_offsets(at::Tensor means, at::Tensor centre, at::Tensor frac, at::Tensor max_dev) {
  const int64_t J = means.size(0), B = means.size(1), T = means.size(2);
  at::Tensor rel = torch::empty({2, T, J * B}, torch::kFloat32);
  at::Tensor bound = torch::zeros({B, T}, torch::kFloat64);
  at::Tensor inc = torch::empty({J * B, 2 * (T - 1)}, torch::kFloat32);
  const double *pm = means.data_ptr<double>(), *pc = centre.data_ptr<double>(), *pf = frac.data_ptr<double>();
  const double* pd = max_dev.data_ptr<double>();
  float *pr = rel.data_ptr<float>(), *pi = inc.data_ptr<float>();
  double* pb = bound.data_ptr<double>();
  const int64_t JB = J * B;
  constexpr int64_t BLOCK = 16;       // windows at a time: the table's rows are written BLOCK columns at once
  for (int64_t j = 0; j < J; ++j) {
    for (int64_t b0 = 0; b0 < B; b0 += BLOCK) {
      const int64_t nb = std::min(BLOCK, B - b0);
      for (int64_t t = 0; t < T; ++t) {
        float *rx = pr + t * JB + j * B + b0, *ry = pr + (T + t) * JB + j * B + b0;
        const double dev = pd[j * T + t];
        for (int64_t e = 0; e < nb; ++e) {
          const int64_t b = b0 + e;
          const double* m = pm + ((j * B + b) * T + t) * 2;
          const double* c = pc + (b * T + t) * 2;
          const double x = m[0] - c[0], y = m[1] - c[1];
          rx[e] = static_cast<float>(x);
          ry[e] = static_cast<float>(y);
          const double v = pf[j * B + b] > 0 ? std::sqrt(std::fma(y, y, x * x)) + dev : 0.0;
          double& bb = pb[b * T + t];
          // torch.amax: NaN wins, else the largest (ties equal: any order)
          bb = (v != v || bb != bb) ? std::numeric_limits<double>::quiet_NaN() : std::max(bb, v);
        }
      }
    }
    for (int64_t b = 0; b < B; ++b) {
      const double* m = pm + (j * B + b) * T * 2;
      float* ic = pi + (j * B + b) * 2 * (T - 1);
      for (int64_t t = 0; t + 1 < T; ++t) {
        ic[2 * t] = static_cast<float>(m[2 * (t + 1)] - m[2 * t]);
        ic[2 * t + 1] = static_cast<float>(m[2 * (t + 1) + 1] - m[2 * t + 1]);
      }
    }
  }
  return {rel, bound, inc};
}

namespace {

template <typename H>
void pair_tables_impl(const double* po, const double* pp, const double* pv, const double* ph, const double* pn,
                      const bool* pk, const double* pm, const double* pd, int64_t B, int64_t V, int64_t L,
                      int64_t n_obs, int64_t n, double l_neg, double u_max, double margin, bool* geo, H* rel,
                      H* vel, H* nrm, H* lat) {
  for (int64_t b = 0; b < B; ++b) {
    for (int64_t t = 0; t < n; ++t) {
      const double ox = po[(b * n_obs + t) * 2], oy = po[(b * n_obs + t) * 2 + 1];
      const double mx = pm[(b * n_obs + t) * 2], my = pm[(b * n_obs + t) * 2 + 1];
      const double bound = pd[b * n + t] + margin;
      const int64_t row = (b * n + t) * V;                  // pair-major: pair b n + t, slot i
      for (int64_t i = 0; i < V; ++i) {
        const int64_t e = (b * V + i) * L + t;
        const double rx = ox - pp[2 * e], ry = oy - pp[2 * e + 1];
        const double hx = ph[2 * e], hy = ph[2 * e + 1], nx = pn[2 * e], ny = pn[2 * e + 1];
        const double par = rx * hx + ry * hy, lt = rx * nx + ry * ny;          // geometry.dot2 (no FMA)
        const double vn = mx * nx + my * ny;
        const double sg = lt > 0 ? 1.0 : (lt < 0 ? -1.0 : (lt != lt ? lt : 0.0));   // torch.sign
        geo[row + i] = pk[e] && par >= l_neg && std::fabs(lt) <= u_max && (lt == 0 || sg * vn < bound);
        rel[2 * (row + i)] = static_cast<H>(rx);
        rel[2 * (row + i) + 1] = static_cast<H>(ry);
        vel[2 * (row + i)] = static_cast<H>(pv[2 * e]);
        vel[2 * (row + i) + 1] = static_cast<H>(pv[2 * e + 1]);
        nrm[2 * (row + i)] = static_cast<H>(nx);
        nrm[2 * (row + i) + 1] = static_cast<H>(ny);
        lat[row + i] = static_cast<H>(lt);
      }
    }
  }
}

}  // namespace

// observed_log_ratio's pair tables (op for op as its torch code: Vehicles.geometry, the skip test's sign condition,
// pair_major of the hot-dtype roundings): for window b, vehicle i, observed step t < n, rel = obs_t - pos_t, par =
// rel . heading, lat = rel . normal, vn = vmean_t . normal (products and one sum, as geometry.dot2), geo = ok and
// par >= -l and |lat| <= u_max and (lat == 0 or sign(lat) vn < max_dev[b, t] + margin). obs, vmean [B, n_obs, 2];
// pos, vel, heading, normal [B, V, L, 2] float64; ok [B, V, L] bool; max_dev [B, n] float64. Returns pair-major
// (geo [B n, V] bool, rel, vel, nrm [B n, V, 2], lat [B n, V]) in ``dtype`` (float32 or float64).
std::vector<at::Tensor> pair_tables(at::Tensor obs, at::Tensor pos, at::Tensor vel, at::Tensor heading,
                                    at::Tensor normal, at::Tensor ok, at::Tensor vmean, at::Tensor max_dev, int64_t n,
                                    double l, double u_max, double margin, bool hot32) {
  const int64_t B = pos.size(0), V = pos.size(1), L = pos.size(2), n_obs = obs.size(1);
  TORCH_CHECK(n <= L && n <= n_obs && vmean.size(1) >= n, "pair_tables: n steps beyond the inputs");
  const auto dt = hot32 ? torch::kFloat32 : torch::kFloat64;
  at::Tensor geo = torch::empty({B * n, V}, torch::kBool);
  at::Tensor rel = torch::empty({B * n, V, 2}, dt), vl = torch::empty({B * n, V, 2}, dt);
  at::Tensor nr = torch::empty({B * n, V, 2}, dt), lt = torch::empty({B * n, V}, dt);
  const int64_t nm = vmean.size(1);
  TORCH_CHECK(nm == n_obs, "pair_tables: vmean and obs of one length");
  auto run = [&](auto* r, auto* v, auto* q, auto* a) {
    pair_tables_impl(obs.data_ptr<double>(), pos.data_ptr<double>(), vel.data_ptr<double>(),
                     heading.data_ptr<double>(), normal.data_ptr<double>(), ok.data_ptr<bool>(),
                     vmean.data_ptr<double>(), max_dev.data_ptr<double>(), B, V, L, n_obs, n, -l, u_max, margin,
                     geo.data_ptr<bool>(), r, v, q, a);
  };
  if (hot32)
    run(rel.data_ptr<float>(), vl.data_ptr<float>(), nr.data_ptr<float>(), lt.data_ptr<float>());
  else
    run(rel.data_ptr<double>(), vl.data_ptr<double>(), nr.data_ptr<double>(), lt.data_ptr<double>());
  return {geo, rel, vl, nr, lt};
}
