// More fused kernels of the forward's hot path (built with fused.cpp into one module; see fused.cpp's header for how
// equality with torch is kept: -ffp-contract=off, the same roundings in the same order).
#include "steps.h"

#include <algorithm>
#include <cstdint>

// forward.yield_jumps for the fused forward: the samples that ever yielded and their corrections' running sums.
// idx[c] [Y_c] int64 flat sample b K + k and val[c] [Y_c, 2] float32 of call c, all at step step[c] (the calls in
// forward_step's order). As the torch code: mark -> who (ascending) and ranks; index_add_ of the corrections in
// float32, in the calls' order (sequential, as torch's index_add_ on one thread); cumsum over the steps with a
// double accumulator rounded to float32 at each step (torch's cumsum of float32 on CPU); then float64. Returns
// (who [W] int64, jumps [W, n_pred, 2] float64).
std::vector<at::Tensor> yield_jumps(std::vector<at::Tensor> idx, std::vector<int64_t> step,
                                    std::vector<at::Tensor> val, int64_t n, int64_t n_pred) {
  std::vector<int64_t> rank(n, 0);
  for (const at::Tensor& t : idx) {
    const int64_t* p = t.data_ptr<int64_t>();
    for (int64_t i = 0; i < t.numel(); ++i) rank[p[i]] = 1;
  }
  int64_t W = 0;
  for (int64_t i = 0; i < n; ++i) W += rank[i];
  at::Tensor who = torch::empty({W}, torch::kInt64);
  int64_t* pw = who.data_ptr<int64_t>();
  int64_t r = 0;
  for (int64_t i = 0; i < n; ++i) {
    if (rank[i]) {
      pw[r] = i;
      rank[i] = r++;
    }
  }
  std::vector<float> jump(static_cast<size_t>(W * n_pred * 2), 0.0f);
  for (size_t c = 0; c < idx.size(); ++c) {
    const int64_t* p = idx[c].data_ptr<int64_t>();
    const float* v = val[c].data_ptr<float>();
    for (int64_t i = 0; i < idx[c].numel(); ++i) {
      float* dst = jump.data() + (rank[p[i]] * n_pred + step[c]) * 2;
      dst[0] = dst[0] + v[2 * i];
      dst[1] = dst[1] + v[2 * i + 1];
    }
  }
  at::Tensor out = torch::empty({W, n_pred, 2}, torch::kFloat64);
  double* po = out.data_ptr<double>();
  for (int64_t w = 0; w < W; ++w) {
    for (int a = 0; a < 2; ++a) {
      double acc = 0.0;
      for (int64_t s = 0; s < n_pred; ++s) {
        const int64_t o = (w * n_pred + s) * 2 + a;
        acc += static_cast<double>(jump[o]);
        po[o] = static_cast<double>(static_cast<float>(acc));
      }
    }
  }
  return {who, out};
}
