"""What the learned multi-view geometry (``bevgs.model.multiview``) measures of a frame, and
the files that keep it: the raw-pixel plane sweep of ``bevgs.sweep`` over each source slot.

The sweep has no parameters, so its output is computed once per frame and source and can
be cached; the head that fuses it with the mono prediction is ``multiview``'s. Here:

* the slots (``SLOTS``: right, prev, next), the hypotheses (``N_BINS`` offset bins over
  +-``OFFSET_RANGE_CM`` around the prior, ``default_offsets``) and the sweep's settings
  (``SWEEP_SETTINGS``, which a cache records with ``sweep_code_fingerprint``);
* one frame's features (``sweep_features``): each source's view and pose (``source_view``),
  its cost volume read out per slot (``slot_features``: score [D], valid share, log energy);
* the frames' features as one batch (``stack_slots``);
* their cache files: float16 packing (``pack_features``, ``unpack_features``), one file per
  frame (``cache_name``, ``cached_sweep_features``) in a folder that records the settings it
  was written with (``check_cache_settings``; an evaluation's: ``eval_cache_settings``). The
  training cache (``bevgs.train.multiview``) stores the same features, and ``bevgs eval
  --sweep-cache`` reuses them across evaluations of one split.
"""

from __future__ import annotations

import re
from pathlib import Path
from time import perf_counter

import torch

from .. import sweep as SW
from .geometry import bin_centres

#: The source slots, in the order the head reads them.
SLOTS = SW.SOURCES
#: Hypotheses: the geometry head's offset bins, 40 of 0.5 cm over [-10, 10] cm around the prior.
N_BINS = 40
OFFSET_RANGE_CM = 10.0
#: log energy features: log(mean energy over the valid hypotheses + ENERGY_EPS), then centred and scaled.
ENERGY_EPS = 1e-6
ENERGY_CENTRE, ENERGY_SCALE = -6.0, 2.0
#: The images are matched high-passed (``sweep.highpass``: less a Gaussian blur of this sigma, px
#: at full resolution), as ``SweepRoad`` matches them.
HIGHPASS_PX = SW.DEFAULT_HIGHPASS_SIGMA_PX
#: Temporal sources' rotations refined from the images (``sweep.refine_rotation``) or the INS's
#: relative pose as recorded: off, as in ``SweepRoad`` (its measurement: the INS's relative
#: attitude is the better on the synthetic drives), and 4x cheaper.
REFINE_POSE = False
#: The sweep's settings (those of ``SweepRoad``'s defaults); a cache records them.
SWEEP_SETTINGS = {"fine": SW.DEFAULT_FINE, "window": SW.DEFAULT_WINDOW, "hypotheses": N_BINS,
                  "span_cm": 2 * OFFSET_RANGE_CM, "pose_refinement": REFINE_POSE, "highpass_sigma_px": HIGHPASS_PX,
                  "score": "ZNCC of the high-passed RGB samples", "format": "bevgs-mv-sweep-2"}


def sweep_code_fingerprint() -> str:
    """sha256 (first 16 hex digits) of the sweep package's sources: a cache records what computed it."""
    import hashlib

    h = hashlib.sha256()
    for f in sorted(Path(SW.__file__).parent.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


#: Batch keys each source reads (``bevgs.model.baselines.SOURCE_KEYS``).
SOURCE_KEYS = {"right": ("right_image", "baseline"), "prev": ("has_prev", "prev_image", "prev_R", "prev_T"),
               "next": ("has_next", "next_image", "next_R", "next_T")}


def default_offsets() -> torch.Tensor:
    """[D] cm: the hypotheses (the geometry head's offset bins)."""
    return bin_centres(N_BINS, -OFFSET_RANGE_CM, OFFSET_RANGE_CM)


def slot_features(score: torch.Tensor, valid: torch.Tensor, energy: torch.Tensor) -> tuple:
    """One source's cost volume [B, D, nz, nx] (score, valid bool, energy) -> the head's
    inputs: (score [B, D, nz, nx], 0 where not valid; valid share [B, nz, nx] in [0, 1];
    log energy [B, nz, nx], centred and scaled, 0 where no hypothesis is valid)."""
    v = valid.to(score.dtype)
    share = v.mean(1)
    e = (energy * v).sum(1) / v.sum(1).clamp_min(1.0)
    loge = ((torch.log(e + ENERGY_EPS) - ENERGY_CENTRE) / ENERGY_SCALE) * (share > 0).to(score.dtype)
    return score * v, share, loge


def cache_name(sequence: str, time: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", f"{sequence}__{time}") + ".pt"



def stack_slots(per_frame: list[dict], B: int, D: int, like: torch.Tensor) -> dict:
    """Per-frame slot features (``sweep_features``' dicts) -> {slot: (score [B, D, nz, nx], share
    [B, nz, nx], log energy [B, nz, nx]) or None where no frame has it}; zeros for the frames
    that lack it."""
    out = {}
    nz, nx = like.shape[-2:]
    for s in SLOTS:
        if all(f.get(s) is None for f in per_frame):
            out[s] = None
            continue
        parts = [[], [], []]
        for f in per_frame:
            t = f.get(s)
            if t is None:
                t = (like.new_zeros(1, D, nz, nx), like.new_zeros(1, nz, nx), like.new_zeros(1, nz, nx))
            for k in range(3):
                parts[k].append(t[k].to(like.device).float())
        out[s] = tuple(torch.cat(p, 0) for p in parts)
    return out


def source_view(name: str, image: torch.Tensor, views: dict):
    """(source image [1, 3, H, W], R [1, 3, 3], T [1, 3], reason it is absent or None) of one frame."""
    if name == "right":
        right = views["right_image"]
        SW.check_same_size("right", right, image)
        R, T = SW.stereo_pose(views["baseline"].to(image.device))
        return right.float(), R.float(), T.float(), None
    img = views[f"{name}_image"]
    SW.check_same_size(name, img, image)
    R, T = views[f"{name}_R"].float().reshape(1, 3, 3), views[f"{name}_T"].float().reshape(1, 3)
    if not bool(views[f"has_{name}"].reshape(-1)[0]):
        return img, R, T, f"no {'previous' if name == 'prev' else 'next'} frame of its drive in its index chunk"
    dist = float(T.norm())
    if dist >= SW.MAX_SOURCE_DISTANCE_M:
        return img, R, T, (f"the {name} frame is {dist:.1f} m away (the sweep takes neighbours closer than "
                           f"{SW.MAX_SOURCE_DISTANCE_M:g} m)")
    return img.float(), R, T, None


@torch.no_grad()
def sweep_features(image, K, R_vert2cam, prior, views: dict, sources, offsets) -> dict:
    """The sweep of one frame (batch of 1: image [1, 3, H, W] full resolution, K, R_vert2cam,
    prior [1, 164, 64] cm) over each of ``sources`` -> {source: (score [1, D, nz, nx], share [1, nz, nx],
    log energy [1, nz, nx]) or None where absent, "reasons": {source: why absent},
    "rotation_deg": {source: [3] the refinement's correction}, "seconds": {source: s}}."""
    out = {"reasons": {}, "rotation_deg": {}, "seconds": {}}
    for name in SLOTS:
        out[name] = None
    reference = None
    for name in sources:
        t0 = perf_counter()
        img, R, T, why = source_view(name, image, views)
        if why is not None:
            out["reasons"][name] = why
            continue
        if reference is None:
            reference = SW.highpass(image.float(), HIGHPASS_PX)
        img = SW.highpass(img.float(), HIGHPASS_PX)
        if name in SW.TEMPORAL and REFINE_POSE:
            ref = SW.refine_rotation(reference, img, K, R_vert2cam, K, R, T, prior)
            R = ref.R
            out["rotation_deg"][name] = [round(float(v), 5) for v in ref.correction_deg[0]]
        vol = SW.cost_volume(reference, [img], K, R_vert2cam, K[:, None], R[:, None], T[:, None], prior, offsets)
        score, share, loge = slot_features(vol.score[:, 0], vol.valid[:, 0], vol.energy[:, 0])
        if not bool((share > 0).any()):
            out["reasons"][name] = f"the {name} view sees none of the ROI"
        else:
            out[name] = (score, share, loge)
        out["seconds"][name] = perf_counter() - t0
    return out


def pack_features(feats: dict) -> dict:
    """``sweep_features``' output -> float16 tensors for a cache file (``unpack_features`` reverses it)."""
    packed = {"reasons": dict(feats["reasons"]), "rotation_deg": dict(feats["rotation_deg"]),
              "seconds": dict(feats["seconds"])}
    for name in SLOTS:
        f = feats.get(name)
        if f is not None:
            packed[name] = {"score": f[0][0].half(), "share": f[1][0].half(), "log_energy": f[2][0].half()}
    return packed


def unpack_features(packed: dict, sources) -> dict:
    out = {"reasons": dict(packed.get("reasons", {})), "rotation_deg": packed.get("rotation_deg", {}),
           "seconds": packed.get("seconds", {})}
    for name in SLOTS:
        f = packed.get(name) if name in sources else None
        out[name] = None if f is None else (f["score"][None].float(), f["share"][None].float(),
                                            f["log_energy"][None].float())
    out["reasons"] = {k: v for k, v in out["reasons"].items() if k in sources}
    return out


def cached_sweep_features(path: Path | None, image, K, R_vert2cam, prior, views, sources, offsets) -> dict:
    """``sweep_features`` through the file ``path`` (None: no cache): the sources it holds are
    read from it, the others computed and added (atomically)."""
    if path is None:
        return sweep_features(image, K, R_vert2cam, prior, views, sources, offsets)
    from ..fileio import atomic_open

    packed = torch.load(path, weights_only=True) if path.is_file() else {"done": []}
    todo = [s for s in sources if s not in packed.get("done", [])]
    if todo:
        new = pack_features(sweep_features(image, K, R_vert2cam, prior, views, todo, offsets))
        for key in ("reasons", "rotation_deg", "seconds"):
            packed.setdefault(key, {}).update(new[key])
        for s in todo:
            if s in new:
                packed[s] = new[s]
        packed["done"] = sorted(set(packed.get("done", [])) | set(todo))
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(path, "wb") as f:
            torch.save(packed, f)
    return unpack_features(packed, sources)


def check_cache_settings(folder: Path, settings: dict) -> None:
    """Write ``settings`` to ``folder/settings.json``, or refuse a folder written with others."""
    import json

    from ..fileio import atomic_write_json

    folder.mkdir(parents=True, exist_ok=True)
    f = folder / "settings.json"
    if f.is_file():
        old = json.loads(f.read_text())
        if old != json.loads(json.dumps(settings)):
            diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
            raise ValueError(f"{folder} holds a sweep cache of other settings ({', '.join(diff)} differ): "
                             "give another folder, or remove this one")
    else:
        atomic_write_json(f, settings)


def eval_cache_settings(data_root, split: str, height: float) -> dict:
    """What an evaluation's sweep cache folder records (``settings.json``)."""
    return {"format": "bevgs-mv-eval-sweep-1", "sweep": SWEEP_SETTINGS, "sweep_code": sweep_code_fingerprint(),
            "camera_height_m": height,
            "data_root": str(Path(data_root).resolve()), "split": split}



__all__ = ["SLOTS", "N_BINS", "OFFSET_RANGE_CM", "SOURCE_KEYS", "SWEEP_SETTINGS", "sweep_code_fingerprint",
           "default_offsets", "slot_features", "cache_name", "stack_slots", "source_view", "sweep_features",
           "pack_features", "unpack_features", "cached_sweep_features", "check_cache_settings",
           "eval_cache_settings"]
