"""The views of the same road a frame can be matched against, as poses of the reference
(left) camera, and the checks that turn bad input into a clear message.

* ``right``: the rig's other camera, a point p of the left camera frame is p - (B, 0, 0) in
  it (the rig's baseline B along the left camera's x axis); the same K.
* ``prev`` / ``next``: the drive's previous / following frame, through the two frames' INS
  records (``frames.frame_relative_pose``: p_other = R p + T; the dataset gives
  ``prev_R``/``prev_T`` and ``next_R``/``next_T``); the same camera, so the same K.
"""

from __future__ import annotations

import torch

#: Source names, in the order the sweep stacks them.
SOURCES = ("right", "prev", "next")
#: Temporal sources whose camera is this far or farther from the reference (m) are not used:
#: RSRD's frames are 0.2 s apart under 40 km/h (< 2.3 m); past 5 m little of the ROI is seen
#: by both, and a pose that far off is a wrong record, not the neighbouring frame.
MAX_SOURCE_DISTANCE_M = 5.0
#: Temporal sources: they have a relative pose from the INS (refined from the images).
TEMPORAL = ("prev", "next")


def parse_sources(text) -> tuple[str, ...]:
    """``"right,prev"`` (or a sequence of names) -> ("right", "prev") in ``SOURCES`` order;
    refuses unknown, repeated or no names."""
    names = [s.strip() for s in (text.split(",") if isinstance(text, str) else text)]
    names = [s for s in names if s]
    unknown = sorted(set(names) - set(SOURCES))
    if unknown:
        raise ValueError(f"unknown sweep source(s) {unknown}; expected some of {list(SOURCES)}, comma-separated")
    if len(set(names)) != len(names):
        raise ValueError(f"sweep sources {names} name a source twice")
    if not names:
        raise ValueError(f"no sweep source given; expected some of {list(SOURCES)}, comma-separated")
    return tuple(s for s in SOURCES if s in names)


def stereo_pose(baseline_m: torch.Tensor, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """(R [B, 3, 3], T [B, 3]) of the right camera from the left: p_right = p - (B, 0, 0)."""
    b = torch.as_tensor(baseline_m).reshape(-1).to(dtype)
    R = torch.eye(3, dtype=dtype, device=b.device).expand(b.numel(), 3, 3).clone()
    T = torch.zeros(b.numel(), 3, dtype=dtype, device=b.device)
    T[:, 0] = -b
    return R, T


def check_same_size(name: str, image: torch.Tensor, reference: torch.Tensor) -> None:
    """A source that shares the reference's K must be an image of the reference's size."""
    if image.dim() != 4 or image.shape[0] != reference.shape[0] or image.shape[1] != reference.shape[1]:
        raise ValueError(f"the {name} image must be [B={reference.shape[0]}, {reference.shape[1]}, H, W] like the "
                         f"left, got {list(image.shape)}")
    if image.shape[-2:] != reference.shape[-2:]:
        raise ValueError(f"the {name} image is {image.shape[-1]}x{image.shape[-2]} (W x H) and the left "
                         f"{reference.shape[-1]}x{reference.shape[-2]}: the {name} view shares the left camera's K, "
                         "so give it at the left image's size (the same crop and scale)")
