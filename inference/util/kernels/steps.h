// The kernels of steps.cpp, bound by fused.cpp's module (see steps.cpp for what each replaces).
#pragma once

#include <torch/extension.h>

#include <vector>

void assemble(at::Tensor path, at::Tensor key, at::Tensor scale, at::Tensor v29, at::Tensor A, at::Tensor origin,
              std::vector<at::Tensor> idx, std::vector<int64_t> step, std::vector<at::Tensor> val, at::Tensor out);

at::Tensor sum_sq_increments(at::Tensor diff, at::Tensor rel_diff, at::Tensor dev_row, at::Tensor mean_row);

std::vector<at::Tensor> thresholds(at::Tensor y, at::Tensor yv, at::Tensor h, at::Tensor nrm, at::Tensor vc,
                                   at::Tensor ok, at::Tensor Rv, double dt, double l, double u_max);

void reduce_block(at::Tensor b, at::Tensor t, at::Tensor slot, at::Tensor att, at::Tensor yld, at::Tensor w,
                  at::Tensor p_att, at::Tensor p_none, at::Tensor p_yield);

std::vector<at::Tensor> class_offsets(at::Tensor means, at::Tensor centre, at::Tensor frac, at::Tensor max_dev);

std::vector<at::Tensor> pair_tables(at::Tensor obs, at::Tensor pos, at::Tensor vel, at::Tensor heading,
                                    at::Tensor normal, at::Tensor ok, at::Tensor vmean, at::Tensor max_dev, int64_t n,
                                    double l, double u_max, double margin, bool hot32);
