"""``python -m inference.cli.kernels build``: compile the fused kernels (``inference.util.kernels``) once, for
``setup.sh``; a command of the CLI layer, which alone prints."""
import sys
import time

from inference.util.kernels import BUILD_DIR, build, capability, module_name

if __name__ == "__main__":
    if sys.argv[1:] != ["build"]:
        sys.exit("usage: python -m inference.cli.kernels build")
    t0 = time.perf_counter()
    build(verbose=False)
    print(f"built {module_name()} ({capability()}) in {BUILD_DIR} in {time.perf_counter() - t0:.0f} s")
