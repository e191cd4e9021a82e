"""The real RGB-D scene that scikit-image ships: Middlebury 2014 "Motorcycle".

`skimage.data.stereo_motorcycle()` returns the left and right views and the
left disparity, downsampled 4x. Depth follows from the scene's calibration,
with the focal length and the disparity offset divided by 4 like the images:
Z = f * B / (d + doffs).

Reference: Scharstein et al., "High-Resolution Stereo Datasets with
Subpixel-Accurate Ground Truth", GCPR 2014.
"""

from __future__ import annotations

import numpy as np
from skimage import data

FOCAL_PX = 994.978
BASELINE_M = 0.193001
DOFFS_PX = 31.086


def disparity_to_depth(disparity: np.ndarray) -> np.ndarray:
    """Disparity of the 4x-downsampled scene (pixels) to depth in metres; 0 where unknown."""
    disparity = np.asarray(disparity, np.float64)
    valid = np.isfinite(disparity) & (disparity > 0)
    depth = np.zeros(disparity.shape, np.float32)
    depth[valid] = FOCAL_PX * BASELINE_M / (disparity[valid] + DOFFS_PX)
    return depth


def load_motorcycle() -> tuple[np.ndarray, np.ndarray]:
    """The left image and its depth.

    Returns:
        `(rgb, depth_m)`: (500, 741, 3) uint8 and (500, 741) float32 metres,
        0 where the disparity is NaN or inf (no ground truth).
    """
    left, _, disparity = data.stereo_motorcycle()
    return np.ascontiguousarray(left), disparity_to_depth(disparity)
