"""The RSRD stereo rig, defined once: the camera every RSRD-like camera of bevgs starts from.

RSRD's left camera at the half-resolution frames the dataset ships and the loaders read
(960 x 540 px, ``config.RSRD_IMAGE_WIDTH`` x ``config.RSRD_IMAGE_HEIGHT``): its pinhole
intrinsics, the baseline to the right camera, and the rows the models keep from the top of
each frame (``config.RSRD_CROP_ROWS``; cropping below leaves the intrinsics as they are).
The render tests' camera, the geometry benchmark, the synthetic generator's calibrations
(drawn near it) and the reconstruction's default right camera use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import RSRD_CROP_ROWS, RSRD_IMAGE_HEIGHT, RSRD_IMAGE_WIDTH


@dataclass(frozen=True)
class StereoRig:
    """A rectified stereo rig: the left camera's pinhole intrinsics (px, at ``width`` x
    ``height``), the baseline (m: the right camera sits this far along the left camera's x),
    the frame size and the rows kept from the top of a frame."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    width: int
    height: int
    crop_rows: int

    @property
    def K(self) -> np.ndarray:
        """[3, 3] the OpenCV intrinsics matrix at the full frame size (a new array each call)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


#: RSRD's rig at the half-resolution frames.
RSRD_RIG = StereoRig(fx=1004.77867, fy=1004.77867, cx=498.22071, cy=259.51755, baseline=0.1188,
                     width=RSRD_IMAGE_WIDTH, height=RSRD_IMAGE_HEIGHT, crop_rows=RSRD_CROP_ROWS)
