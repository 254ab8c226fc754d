"""Fused C++ kernels of the sampler's hot loops (``fused.cpp``, ``steps.cpp``): the same function as the torch code they replace,
op for op, tested equal to it (``tests/test_kernels.py``); the torch code stays the reference and the fallback.

Built once by ``python -m inference.cli.kernels build`` (``setup.sh`` runs it) into ``_build/`` beside this file, under a
name carrying the source's hash and torch's CPU capability, so a stale or foreign build is never loaded; importing
never compiles. ``fused()`` is the loaded module, or None (not built, another capability, ``OSP_KERNEL=torch``, or more
than one torch thread): the callers then run their torch code. ``in_use()`` names the path for ``bench`` and the CI test.
"""
from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
from functools import lru_cache
from pathlib import Path

import torch

HERE = Path(__file__).parent
SOURCES = [HERE / "fused.cpp", HERE / "steps.cpp"]      # compiled; fused.cpp binds them all (steps.h declares)
HEADERS = [HERE / "numerics.h", HERE / "steps.h"]       # included: in the build's hash too
BUILD_DIR = Path(__file__).with_name("_build")
# the -m flags of torch's own kernels of each capability (at::vec::Vectorized must be the same code as torch's)
ISA_FLAGS = {"AVX512": ["-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512dq", "-mfma"],
             "AVX2": ["-mavx2", "-mfma"], "DEFAULT": []}
CFLAGS = ["-O3", "-ffp-contract=off"]          # fuse nothing the torch code does not (fused.cpp's header)


def capability() -> str:
    """The vector ISA torch dispatches to here (``AVX512``, ``AVX2`` or ``DEFAULT``)."""
    cap = torch.backends.cpu.get_cpu_capability()
    return cap if cap in ISA_FLAGS else "DEFAULT"


def module_name(cap: str | None = None) -> str:
    """The extension's name: a hash of the source, the flags and torch's version, and the capability (a changed
    source, torch or ISA is another module, never a stale one)."""
    text = b"".join(f.read_bytes() for f in SOURCES + HEADERS) + " ".join(CFLAGS + [torch.__version__]).encode()
    digest = hashlib.sha256(text).hexdigest()[:12]
    return f"osp_fused_{(cap or capability()).lower()}_{digest}"


def build(verbose: bool = False):
    """Compile ``SOURCES`` for this machine's capability into ``BUILD_DIR`` (ninja, g++); the loaded module."""
    from torch.utils.cpp_extension import load
    cap = capability()
    BUILD_DIR.mkdir(exist_ok=True)
    flags = CFLAGS + ISA_FLAGS[cap] + ([f"-DCPU_CAPABILITY={cap}", f"-DCPU_CAPABILITY_{cap}"] if cap != "DEFAULT"
                                       else [])
    module = load(module_name(cap), [str(f) for f in SOURCES], extra_cflags=flags, build_directory=str(BUILD_DIR),
                  verbose=verbose)
    for old in BUILD_DIR.glob("osp_fused_*.so"):          # earlier builds: never loaded again
        if old.stem != module_name(cap):
            old.unlink()
    return module


def fused():
    """The built module for this source and capability, or None (the torch path runs): also None with more than
    one torch thread, where torch splits an op's elements among threads and so moves the elements its vector loop
    leaves to the scalar one (``fused.cpp`` reproduces the one-thread split)."""
    if torch.get_num_threads() != 1:
        return None
    return load_module()


@lru_cache(maxsize=1)
def load_module():
    """The built module (``fused``), loaded once, or None (not built, another capability, ``OSP_KERNEL=torch``)."""
    if os.environ.get("OSP_KERNEL", "fused") == "torch":
        return None
    name = module_name()
    path = BUILD_DIR / f"{name}.so"
    if not path.exists():
        return None
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    spec = importlib.util.spec_from_file_location(name, str(path), loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module if module.capability() == capability() else None


def in_use() -> str:
    """``"fused"`` when the compiled kernels run (one torch thread), else ``"torch"``."""
    return "fused" if fused() is not None else "torch"


def reload() -> None:
    """Forget the loaded module, so that ``OSP_KERNEL`` is read again (tests switch paths with it)."""
    load_module.cache_clear()
