"""Shared fixtures: paths of the reference data and a tiny synthetic Cornell-layout dataset."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from stackgrasp.data.formats import write_cornell_rects
from stackgrasp.geometry import rbox_to_corners

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def cornell_rgd_dir() -> Path:
    d = SHARED_DATA / "cornell-rgd-224"
    if not d.is_dir():
        pytest.skip(f"reference data not found at {d} (the project's shared/data folder)")
    return d


def make_tiny_cornell(root: Path, n: int = 8, size: int = 64, seed: int = 0) -> Path:
    """``n`` R,G,D pngs of one bright bar each, with 2 grasps across the bar, in Cornell layout."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img = np.zeros((size, size, 3), np.uint8)
        cx, cy = rng.uniform(size * 0.35, size * 0.65, 2)
        theta = rng.uniform(0, 180)
        bar = np.array([cx, cy, size * 0.5, size * 0.12, theta])
        cv2.fillPoly(img, [np.round(rbox_to_corners(bar)).astype(np.int32)], (200, 180, 120))
        # grasps close across the bar (theta + 90), opening a bit wider than the bar
        grasps = np.array(
            [[cx, cy, size * 0.25, size * 0.1, theta + 90], [cx + 0.1 * size * np.cos(np.radians(theta)),
              cy - 0.1 * size * np.sin(np.radians(theta)), size * 0.25, size * 0.1, theta + 90]]
        )
        name = f"pcd{1000 + i:04d}"
        cv2.imwrite(str(root / f"{name}r.png"), img[..., ::-1])
        write_cornell_rects(root / f"{name}cpos.txt", grasps)
    return root


@pytest.fixture()
def tiny_cornell(tmp_path: Path) -> Path:
    return make_tiny_cornell(tmp_path / "cornell")


@pytest.fixture()
def one_torch_thread():
    """One torch thread for the test: on a 2-core machine shared with other jobs it is faster
    and steadier than two. Use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
