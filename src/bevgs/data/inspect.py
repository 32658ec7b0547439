"""Dataset statistics and check figures (``bevgs inspect``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import DataConfig
from ..frames import ins_pose, valid_elevation_mask
from ..fileio import atomic_save_figure, atomic_write_json
from ..figures import elevation_figure, roi_overlay_figure
from .safe_paths import rsrd_time
from .rsrd import SPLITS, DatasetError, RSRDDataset, RSRDLayout, load_gt


def dataset_statistics(root, splits=SPLITS, layout: RSRDLayout | None = None) -> dict:
    """Frames, sequences, elevation range, valid-cell share, pitch/roll range per split
    (the splits that have an index folder). ``layout`` places the dataset's folders
    apart (default: all under ``root``)."""
    layout = layout or RSRDLayout(root)
    stats = {}
    for split in splits:
        if not (layout.filenames / split).is_dir():
            continue
        ds = RSRDDataset(split=split, config=DataConfig(skip_bad=True), layout=layout)
        elev, valid_share, pitch, roll = [], [], [], []
        for i, frame in enumerate(ds.frames):
            gt, mask = load_gt(ds.layout.gt_path(split, frame.record["time"]))
            valid = valid_elevation_mask(gt, mask)
            valid_share.append(valid.mean())
            if valid.any():
                elev.append((gt[valid].min(), gt[valid].max(), gt[valid].mean()))
            p, r, _, _ = ins_pose(frame.record, ds.calibration(frame.record["time"]).R)
            pitch.append(p)
            roll.append(r)
        e = np.array(elev) if elev else np.zeros((0, 3))
        stats[split] = {
            "frames": len(ds),
            "skipped": len(ds.skipped),
            "sequences": len({f.sequence for f in ds.frames}),
            "chunks": len({f.chunk for f in ds.frames}),
            "elevation_cm": {"min": float(e[:, 0].min()) if len(e) else None,
                             "max": float(e[:, 1].max()) if len(e) else None,
                             "mean": float(e[:, 2].mean()) if len(e) else None},
            "valid_cell_share": float(np.mean(valid_share)) if valid_share else None,
            "pitch_deg": [float(np.rad2deg(min(pitch))), float(np.rad2deg(max(pitch)))] if pitch else None,
            "roll_deg": [float(np.rad2deg(min(roll))), float(np.rad2deg(max(roll)))] if roll else None,
        }
        if ds.skipped.reasons:
            stats[split]["skip_reasons"] = ds.skipped.reasons
    return stats


def figure_split(stats: dict, asked: str | None = None) -> str:
    """The split to draw figures from: ``asked`` when it exists, else the first split with
    frames (a dataset may have only a test split)."""
    if asked is not None:
        if asked not in stats:
            raise DatasetError(f"no '{asked}' split to draw figures from; this dataset has "
                               f"{', '.join(stats) or 'no split'}")
        return asked
    for split, s in stats.items():
        if s["frames"]:
            return split
    return next(iter(stats))


def write_figures(root, out: Path, split: str = "train", count: int = 3,
                  layout: RSRDLayout | None = None) -> list[Path]:
    """For ``count`` frames spread over the split: the image (left and right) with the
    projected ROI grid drawn on the GT surface, and the GT elevation map."""
    import matplotlib.pyplot as plt

    out = Path(out)
    ds = RSRDDataset(split=split, config=DataConfig(skip_bad=True), layout=layout or RSRDLayout(root))
    written = []
    for i in np.linspace(0, len(ds) - 1, min(count, len(ds))).round().astype(int):
        s = ds[int(i)]
        rsrd_time(s["time"], "index record", error=DatasetError)  # it names the figures written into out
        cam = ds.camera(int(i))
        gt = np.where(s["valid"].numpy(), s["ele_gt"].numpy(), np.nan)
        for side, key in (("left", "image"), ("right", "right_image")):
            img = s[key].permute(1, 2, 0).numpy()
            fig = roi_overlay_figure(img, cam, gt, f"{s['time']} {side}: ROI grid on the GT surface",
                                     right=side == "right")
            path = out / f"{s['time']}_{side}_roi.png"
            atomic_save_figure(path, fig)
            plt.close(fig)
            written.append(path)
        fig = elevation_figure([(f"GT {s['time']}", s["ele_gt"].numpy(), s["valid"].numpy())])
        path = out / f"{s['time']}_gt.png"
        atomic_save_figure(path, fig)
        plt.close(fig)
        written.append(path)
    return written


def format_statistics(stats: dict, max_reasons: int = 20) -> str:
    """The console summary, with every skipped frame's reason (the first ``max_reasons``
    per split; ``stats.json`` has them all)."""
    lines = []
    for split, s in stats.items():
        e = s["elevation_cm"]
        lines.append(f"[{split}] {s['frames']} frames ({s['skipped']} skipped), {s['sequences']} sequences, "
                     f"{s['chunks']} chunks")
        if e["min"] is not None:
            lines.append(f"  elevation {e['min']:.2f} .. {e['max']:.2f} cm (mean {e['mean']:.2f}), "
                         f"valid cells {100 * s['valid_cell_share']:.1f}%")
        if s["pitch_deg"]:
            lines.append(f"  camera pitch {s['pitch_deg'][0]:.2f} .. {s['pitch_deg'][1]:.2f} deg, "
                         f"roll {s['roll_deg'][0]:.2f} .. {s['roll_deg'][1]:.2f} deg")
        reasons = s.get("skip_reasons", [])
        for r in reasons[:max_reasons]:
            lines.append(f"  skipped: {r}")
        if len(reasons) > max_reasons:
            lines.append(f"  ... and {len(reasons) - max_reasons} more skipped frame(s) (stats.json lists them all)")
    return "\n".join(lines)


def save_statistics(stats: dict, path: Path) -> None:
    atomic_write_json(path, stats)  # strict JSON: a missing value is null, never NaN
