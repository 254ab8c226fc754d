#!/usr/bin/env bash
# One command sets up: a virtual environment in .venv/ with the CPU build of torch and every extra
# (arviz, distributed, test with ruff, notebooks, docs with Sphinx and myst-nb).
set -euo pipefail
cd "$(dirname "$0")"
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -c constraints.txt -e ".[dev]"
.venv/bin/python -m ipykernel install --sys-prefix --name python3 >/dev/null
# the sampler's fused C++ kernels (inference/util/kernels), compiled once for this machine (g++, ninja; about a
# minute); without them the sampler runs its torch code, the same results, slower (CI's tests fail then)
.venv/bin/python -m inference.cli.kernels build \
    || echo "setup: the fused kernels did not build (g++ and ninja needed); the sampler falls back to its torch code" >&2
echo "set up: .venv/ ready; try .venv/bin/osp-pyro --help"
