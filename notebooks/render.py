"""Render the notebooks as documents: run each one in full mode and store the copy with its outputs.

    python notebooks/render.py [names]           # names: 01, 03_inference_comparison, ...; default: all three
    python notebooks/render.py --prose [names]   # only copy the markdown cells into the rendered copies

Each source ``notebooks/<name>.ipynb`` (stored without outputs) is executed top to bottom by nbclient in a
fresh ``python3`` kernel whose working directory is ``notebooks/`` (as Jupyter runs it), with ``OSP_SMOKE`` and
``CI`` removed from the environment, i.e. in full mode. The executed copy is written atomically to
``docs/notebooks/<name>.ipynb``; the seconds, size and figures of each are printed. A copy that did not print
"smoke mode: False", or that is over 2 MB, is not written.

``--prose`` executes nothing: for a rendered copy whose code cells are the source's, it replaces the markdown
cells by the source's (a change of prose only). Any change to a code cell needs a full render.
``tests/test_notebooks.py`` checks that every rendered copy has the source's cells.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import nbformat

HERE = Path(__file__).resolve().parent
SOURCES = sorted(HERE.glob("*.ipynb"))
OUT = HERE.parent / "docs" / "notebooks"
MAX_BYTES = 2_000_000
CELL_TIMEOUT_S = 1800


def pick(names: list[str]) -> list[Path]:
    if not names:
        return SOURCES
    chosen = []
    for name in names:
        stem = Path(name).name.removesuffix(".ipynb")
        found = [p for p in SOURCES if p.stem == stem or p.stem.startswith(stem + "_")]
        if len(found) != 1:
            sys.exit(f"render.py: {name!r} names no single notebook of {[p.stem for p in SOURCES]}")
        chosen += found
    return chosen


def outputs(nb):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]


def write_atomic(nb, path: Path) -> int:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            nbformat.write(nb, f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)                 # mkstemp's file is private; the copy is a document
        size = os.path.getsize(tmp)
        if size > MAX_BYTES:
            raise SystemExit(f"render.py: {path.name} would be {size / 1e6:.2f} MB (limit {MAX_BYTES / 1e6:g} MB); "
                             "not written")
        os.replace(tmp, path)
        return size
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def render(src: Path) -> None:
    from nbclient import NotebookClient

    nb = nbformat.read(src, as_version=4)
    client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3", record_timing=False,
                            resources={"metadata": {"path": str(HERE)}})
    t0 = time.perf_counter()
    client.execute()                                  # raises CellExecutionError on the first failing cell
    seconds = time.perf_counter() - t0
    text = "".join(o.get("text", "") for o in outputs(nb) if o.output_type == "stream")
    if "smoke mode: False" not in text:
        raise SystemExit(f"render.py: {src.name} did not run in full mode (no 'smoke mode: False' printed)")
    figures = sum("image/png" in o.get("data", {}) for o in outputs(nb))
    size = write_atomic(nb, OUT / src.name)
    print(f"{src.stem}: {seconds:.0f} s in full mode ({seconds / 60:.1f} min), {size / 1e6:.2f} MB, "
          f"{figures} figures -> {(OUT / src.name).relative_to(HERE.parent)}", flush=True)


def copy_prose(src: Path) -> None:
    source, rendered = nbformat.read(src, as_version=4), nbformat.read(OUT / src.name, as_version=4)
    shape = [(c.cell_type, c.source if c.cell_type == "code" else None) for c in source.cells]
    if shape != [(c.cell_type, c.source if c.cell_type == "code" else None) for c in rendered.cells]:
        raise SystemExit(f"render.py: {src.name}: the code cells differ from the rendered copy's; render it in full")
    for a, b in zip(source.cells, rendered.cells, strict=True):
        if a.cell_type == "markdown":
            b.source = a.source
    size = write_atomic(rendered, OUT / src.name)
    print(f"{src.stem}: markdown copied, {size / 1e6:.2f} MB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="notebooks to render (default: all)")
    ap.add_argument("--prose", action="store_true", help="copy the markdown cells only, execute nothing")
    args = ap.parse_args()
    for var in ("OSP_SMOKE", "CI"):                   # full mode: the kernel inherits this environment
        os.environ.pop(var, None)
    for src in pick(args.names):
        (copy_prose if args.prose else render)(src)


if __name__ == "__main__":
    main()
