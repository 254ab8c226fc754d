// The numerics fused.cpp shares with torch: its vector width, MKL's VML calls in torch's mode, the vector and
// scalar forms of sigmoid and hypot as torch's cpu_kernel_vec splits a call, and the model's small functions
// (risk, influence) built from them. Included once, by fused.cpp (see its header for why each is torch's own).
#pragma once

#include <torch/extension.h>
#include <ATen/cpu/vec/vec.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace {

using Vec = at::vec::Vectorized<float>;
constexpr int LANES = Vec::size();
constexpr int64_t TAIL = 2 * LANES;      // cpu_kernel_vec's vector loop step: the rest runs the scalar op

}  // namespace

// torch's log10_ / exp_ of contiguous float tensors: MKL's VML (at::vml, ATen/cpu/vml.h), with torch's mode
extern "C" {
void vmsLog10(const int n, const float* a, float* r, const int64_t mode);
void vmsExp(const int n, const float* a, float* r, const int64_t mode);
void vmsLn(const int n, const float* a, float* r, const int64_t mode);
}

namespace {

constexpr int64_t VML_MODE = 0x00000002 | 0x00140000 | 0x00000100;    // VML_HA | VML_FTZDAZ_OFF | VML_ERRMODE_IGNORE

void vlog10(float* a, int n) {
  if (n > 0) vmsLog10(n, a, a, VML_MODE);
}

void vexp(float* a, int n) {
  if (n > 0) vmsExp(n, a, a, VML_MODE);
}

void vln(float* a, int n) {
  if (n > 0) vmsLn(n, a, a, VML_MODE);
}

float vec_exp1(float x) {          // one element through the vector exp (torch's vector path)
  float buf[LANES] = {0};
  buf[0] = x;
  Vec::loadu(buf).exp().store(buf);
  return buf[0];
}

// torch.sigmoid's element i of a call over n elements: the vector form 1 / (1 + exp(0 - a)) in the vector loop,
// the scalar form 1 / (1 + std::exp(-a)) in its tail
float sigmoid_at(float a, int64_t i, int64_t n) {
  if (i >= n - n % TAIL) return 1.0f / (1.0f + std::exp(-a));
  return 1.0f / (vec_exp1(0.0f - a) + 1.0f);
}

// out[i] = sigmoid_at(a[i], start + i, n) for i < cnt, the vector part 16 (AVX512) elements at a time
void sigmoid_row(const float* a, float* out, int64_t start, int64_t cnt, int64_t n) {
  for (int64_t i = 0; i < cnt; i += LANES) {
    int c = static_cast<int>(std::min<int64_t>(LANES, cnt - i));
    Vec e = (Vec(0.0f) - Vec::loadu(a + i, c)).exp();
    (Vec(1.0f) / (e + Vec(1.0f))).store(out + i, c);
  }
  const int64_t tail = n - n % TAIL;
  for (int64_t i = std::max<int64_t>(0, tail - start); i < cnt; ++i) out[i] = 1.0f / (1.0f + std::exp(-a[i]));
}

// torch.hypot of a call over n elements: the vector form in the vector loop, std::hypot in its tail; the vector
// part 16 (AVX512) lanes at a time (out resized to n)
void hypot_call(const float* x, const float* y, std::vector<float>& out, int64_t n) {
  out.resize(n);
  const int64_t tail = n - n % TAIL;         // a multiple of LANES
  for (int64_t i = 0; i < tail; i += LANES) Vec::loadu(x + i).hypot(Vec::loadu(y + i)).store(out.data() + i);
  for (int64_t i = tail; i < n; ++i) out[i] = std::hypot(x[i], y[i]);
}

struct Risk {                  // kernel.Risk: f_beta by bilinear interpolation of an nb x nb grid (border padding)
  const float* grid;           // [nb, nb] rows log10 d, columns log10 tau
  int nb;
  float bias, scale, half_scale, shift, far, far_mul;
  bool far_past;               // far >= 1: any clipped coordinate will do (apart * (4 far + 4))
  float eps_v, floor2, floor1;

  // beta.z of n pairs (kernel.Risk.logit); px, py, pp, wx, wy [n]; z [n] out; t1, t2 [n] scratch
  void logit(const float* __restrict__ px, const float* __restrict__ py, const float* __restrict__ pp,
             const float* __restrict__ wx, const float* __restrict__ wy, int n, float* __restrict__ z,
             float* __restrict__ t1, float* __restrict__ t2, float* __restrict__ apart) const {
    for (int i = 0; i < n; ++i) {
      float w2 = std::fma(wy[i], wy[i], wx[i] * wx[i]);
      w2 = std::max(w2, eps_v);
      float pw = std::fma(py[i], wy[i], px[i] * wx[i]);
      float nt = pw / w2;
      float d2 = std::fma(-pw, nt, pp[i]);
      d2 = std::max(d2, floor2);
      apart[i] = nt > 0.0f ? 1.0f : 0.0f;
      t1[i] = std::max(-nt, floor1);
      t2[i] = d2;
    }
    vlog10(t1, n);
    vlog10(t2, n);
    if (far_past)                  // the branch outside the loop, so that it vectorises
      sample<true>(t1, t2, apart, n, z);
    else
      sample<false>(t1, t2, apart, n, z);
  }

  // the grid's bilinear value at the clipped coordinates of log10 t1, log10 t2 (apart: 1 where past the far end)
  template <bool FarPast>
  void sample(const float* __restrict__ t1, const float* __restrict__ t2, const float* __restrict__ apart, int n,
              float* __restrict__ z) const {
    const float sf = static_cast<float>(nb - 1) / 2, mx = static_cast<float>(nb - 1);
    // the members as locals: the stores to z may not alias them, so the loop vectorises (gathers from G)
    const float* __restrict__ G = grid;
    const int NB = nb;
    const float bias = this->bias, scale = this->scale, half_scale = this->half_scale, shift = this->shift;
    const float far = this->far, far_mul = this->far_mul;
    for (int i = 0; i < n; ++i) {
      float ct = t1[i] * scale + shift;
      float cd = t2[i] * half_scale + shift;
      if (FarPast) {
        float a = apart[i] * far_mul;
        ct = ct + a;
        cd = cd + a;
      } else {
        ct = std::fma(apart[i], far - ct, ct);
        cd = std::fma(apart[i], far - cd, cd);
      }
      // grid_sample(bilinear, border, align_corners): x = tau column, y = d row
      float x = std::min(mx, std::max((ct + 1.0f) * sf, 0.0f));
      float y = std::min(mx, std::max((cd + 1.0f) * sf, 0.0f));
      // floor of x, y in [0, nb - 1] (never NaN: the clamps above): truncation, with floor's sign of -0 (the
      // loop vectorises; std::floor does not without -fno-trapping-math)
      float xw = std::copysign(static_cast<float>(static_cast<int>(x)), x);
      float yn = std::copysign(static_cast<float>(static_cast<int>(y)), y);
      float w = x - xw, e = 1.0f - w, nn = y - yn, s = 1.0f - nn;
      float nw = s * e, ne = s * w, sw = nn * e, se = nn * w;
      int ix = static_cast<int>(xw), iy = static_cast<int>(yn);
      bool em = ix + 1 < NB, sm = iy + 1 < NB;
      // the neighbours outside the grid read 0: loaded clamped inside it, then zeroed (unconditional loads, so
      // the loop vectorises)
      const int ie = em ? ix + 1 : ix, is = sm ? iy + 1 : iy;
      const float g_ne = G[iy * NB + ie], g_sw = G[is * NB + ix], g_se = G[is * NB + ie];
      float v_nw = G[iy * NB + ix];
      float v_ne = em ? g_ne : 0.0f;
      float v_sw = sm ? g_sw : 0.0f;
      float v_se = (em && sm) ? g_se : 0.0f;
#if 1   // torch's grid sampler's bilinear sum compiles to this FMA chain (tested)
      float r = std::fma(v_se, se, std::fma(v_sw, sw, std::fma(v_ne, ne, v_nw * nw)));
#else
      float r = v_nw * nw + v_ne * ne + v_sw * sw + v_se * se;
#endif
      z[i] = r + bias;
    }
  }
};

// Risk from the 7 constants at c[o..o+6] (kernel.Risk.constants: bias, scale, shift, far, eps_v, floor, nb)
Risk risk_at(const float* grid, const std::vector<double>& c, size_t o) {
  return Risk{grid, static_cast<int>(c[o + 6]), static_cast<float>(c[o]), static_cast<float>(c[o + 1]),
              static_cast<float>(0.5 * c[o + 1]), static_cast<float>(c[o + 2]), static_cast<float>(c[o + 3]),
              static_cast<float>(4.0 * c[o + 3] + 4.0), c[o + 3] >= 1.0, static_cast<float>(c[o + 4]),
              static_cast<float>(c[o + 5] * c[o + 5]), static_cast<float>(c[o + 5])};
}

// functions.influence: f_u(|x_perp|) by linear interpolation of the n_u nodes on [0, u_max] (torch.lerp's
// vector form, an FMA; its scalar form is the same FMA when contracted, checked by the tests)
float influence(float lat, const float* u, int n_u, float step) {
  float pos = (std::fabs(lat) - 0.0f) / step;
  pos = std::min(static_cast<float>(n_u - 1), std::max(pos, 0.0f));
  float fi = std::min(std::floor(pos), static_cast<float>(n_u - 2));
  int i = static_cast<int>(fi);
  float f = pos - fi;
  float a = u[i], b = u[i + 1];
  bool small = std::fabs(f) < 0.5f;
  return std::fma(small ? f : f - 1.0f, b - a, small ? a : b);
}

struct Yield {
  int64_t w, k;
  float lat, vx, vy;
};

}  // namespace
