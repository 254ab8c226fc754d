"""Re-render every results page (docs/results/*.md) and the README's headline table from the committed JSON.

    .venv/bin/python benchmarks/render.py
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pages import render_all  # noqa: E402

if __name__ == "__main__":
    written = render_all()
    for path in written:
        print(f"wrote {path.relative_to(Path(__file__).resolve().parent.parent)}")
    if not written:
        print("every page is up to date")
