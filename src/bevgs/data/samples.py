"""What a branch reads from a dataset: a view keeping some sample keys, optionally
cached in memory and augmented.

The synthetic sets are small and decoding JPEGs every epoch dominates CPU training,
so training keeps decoded samples in memory. Cached images are stored as uint8 (4x
smaller than float; the JPEGs hold no more than 8 bits anyway) and turned back into
the same float [0, 1] values on access. Augmentation (``bevgs.data.augment``) runs
after the cache, so every epoch sees fresh jitter.
"""

from __future__ import annotations

import dataclasses

import torch
from torch.utils.data import Dataset

from ..config import Config
from .augment import IMAGE_KEYS, photometric_augment
from .rsrd import RSRDDataset

#: Sample keys the geometry branch reads (the rest, e.g. the right image, is dropped).
GEOMETRY_KEYS = ("image", "K", "R_vert2cam", "R_l2c", "ele_gt", "valid", "time", "sequence")
#: Sample keys the texture branch (and the full model's evaluation) reads.
TEXTURE_KEYS = ("image", "right_image", "K", "baseline", "R_vert2cam", "R_l2c", "ele_gt", "valid", "time",
                "sequence")
#: Keys of the next frame, present where the dataset loads it (``with_next``).
NEXT_KEYS = ("has_next", "next_image", "next_R", "next_T")
#: Which keys each branch reads.
BRANCH_KEYS = {"geometry": GEOMETRY_KEYS, "texture": TEXTURE_KEYS}


class Samples(Dataset):
    """``base``'s samples restricted to ``keys``; the first ``limit`` only when given."""

    def __init__(self, base: Dataset, keys=GEOMETRY_KEYS, cache: bool = False, limit: int | None = None,
                 augment: bool = False):
        self.base = base
        self.keys = tuple(keys)
        self.n = len(base) if limit is None else min(limit, len(base))
        self.cache = {} if cache else None
        self.augment = augment  # photometric augmentation, after the cache, same jitter on every image

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if self.cache is not None and i in self.cache:
            s = dict(self.cache[i])
        else:
            s = self.base[i]
            s = {k: s[k] for k in self.keys if k in s}
            if self.cache is not None:
                self.cache[i] = {k: (v.mul(255).round().to(torch.uint8) if k in IMAGE_KEYS else v)
                                 for k, v in s.items()}
        for k in IMAGE_KEYS:
            if k in s and s[k].dtype == torch.uint8:
                s[k] = s[k].float() / 255.0
        return photometric_augment(s) if self.augment else s

    def camera(self, i):
        return self.base.camera(i)


def open_samples(data_root, cfg: Config, split: str, branch: str = "geometry", with_next: bool = False,
                 cache: bool = False, limit: int | None = None, augment: bool = False) -> Samples:
    """The ``split`` of the dataset at ``data_root`` as ``branch`` reads it, loaded with
    ``cfg.data``; augmented when ``augment`` (a trainer's training frames with
    ``cfg.data.augment`` set; never what is evaluated or calibrated)."""
    if branch not in BRANCH_KEYS:
        raise ValueError(f"unknown branch {branch!r}; expected one of {sorted(BRANCH_KEYS)}")
    dc = dataclasses.replace(cfg.data, with_next=with_next)
    keys = BRANCH_KEYS[branch] + (NEXT_KEYS if with_next else ())
    return Samples(RSRDDataset(data_root, split=split, config=dc), keys, cache=cache, limit=limit, augment=augment)
