"""The DUT clips' scene images (ROI-cropped backgrounds) placed in the canonical frame, for figures."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _dut_data_dir(data_root) -> Path:
    """``<root>/dut/data`` from the shared data root, the ``dut`` folder or its ``data`` folder."""
    root = Path(data_root)
    for base in (root / "dut" / "data", root / "data", root):
        if (base / "backgrounds").is_dir():
            return base
    raise FileNotFoundError(f"no DUT backgrounds folder under {root} (expected dut/data/backgrounds)")


def background_path(data_root, clip: str) -> Path:
    return _dut_data_dir(data_root) / "backgrounds" / f"{clip}_background_GSOC.png"


def read_ratio(data_root, clip: str) -> float:
    """Pixels per meter of a DUT clip (``ratios/<clip>_ratio_pixel2meter.txt``)."""
    path = _dut_data_dir(data_root) / "ratios" / f"{clip}_ratio_pixel2meter.txt"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no pixel-to-meter ratio for clip {clip!r}")
    return float(path.read_text().split()[0])


def background_extent(shape, ratio: float) -> tuple[float, float, float, float]:
    """(left, right, bottom, top) in canonical meters of an image [H, W, ...] with ``ratio`` pixels per meter,
    for ``imshow(origin="upper")``: pixel (u, v) sits at x = u / ratio, y = -v / ratio."""
    h, w = shape[0], shape[1]
    return (0.0, w / ratio, -h / ratio, 0.0)


def load_background(data_root, clip: str) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """(image [H, W, 3] float in [0, 1], extent (left, right, bottom, top) in canonical meters, y up).

    ``data_root``: the shared data folder (``osp_pyro.data.data_root()``), its ``dut`` folder or ``dut/data``.
    """
    from matplotlib.image import imread
    path = background_path(data_root, clip)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no background image for clip {clip!r}")
    image = imread(path)
    return image, background_extent(image.shape, read_ratio(data_root, clip))
