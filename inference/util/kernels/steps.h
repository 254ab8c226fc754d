// The kernels of steps.cpp, bound by fused.cpp's module (see steps.cpp for what each replaces).
#pragma once

#include <torch/extension.h>

#include <vector>

std::vector<at::Tensor> yield_jumps(std::vector<at::Tensor> idx, std::vector<int64_t> step,
                                    std::vector<at::Tensor> val, int64_t n, int64_t n_pred);
