"""Training the learned relief read-out (``bevgs.model.relief_head``) on a cache.

The mono net is frozen and the views' plane and relief have no parameters, so what the head
reads of a frame never changes. ``build_cache`` runs the relief read-out with no head
(``SweepPlaneGeometry``, ``readout="relief"``) once per frame of the training data and stores
the head's features, the plane the read-out keeps, the GT and its mask, float16, in one file
per frame under ``RUN/cache/`` (written atomically; ``cache/settings.json`` records the
sources, the mono net and the data, and a cache of other settings is refused; frames already
cached are skipped, so an interrupted run resumes). ``train_relief_head`` then trains the head
alone on the cache:

* target: the GT less the read-out's plane (the head corrects the shape only);
* loss: L1 of the shape on the valid GT cells (the AAE) + ``NLL_WEIGHT`` x the Laplace
  negative log-likelihood of that error (the shape detached) under the head's scale b;
* a left-right mirror of each batch with probability one half (the road, the rig and the
  grid are near symmetric);
* AdamW, cosine decay of the LR to a twentieth; after each epoch the state in
  ``checkpoints/last.pt`` (what ``--resume`` reads) and, when the validation AAE (the first
  ``val_drives`` drives, held out of training) is the lowest yet, the head in
  ``relief_head.safetensors`` (+ ``.json``: the run's settings, its curves and the best epoch).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch

CACHE_FORMAT = "bevgs-relief-cache-1"
#: Weight of the Laplace NLL (the spread) against the L1 of the shape.
NLL_WEIGHT = 0.1
HEAD_FILE = "relief_head.safetensors"


def _cache_settings(data_root, split, sources, mono_desc, mono_fp) -> dict:
    return {"format": CACHE_FORMAT, "data_root": str(Path(data_root).resolve()), "split": split,
            "sources": list(sources), "mono": mono_desc, "mono_fingerprint": mono_fp}


def build_cache(model, dataset, folder: Path, log=print) -> list[Path]:
    """Cache what the relief head reads of each frame of ``dataset`` (``eval.geometry.sweep_samples``
    of ``model.sweep``) under ``folder``; returns the frames' files, in order (a frame whose relief
    was not found has ``found`` False and is left out of training)."""
    from ..fileio import atomic_open
    from ..model.inputs import run_model

    files, t_start, done = [], time.perf_counter(), 0
    for i in range(len(dataset)):
        sample = dataset[i]
        path = folder / f"{sample['sequence']}_{sample['time']}.pt"
        if not path.is_file():
            t0 = time.perf_counter()
            batch = {k: (v[None] if torch.is_tensor(v) else [v]) for k, v in sample.items()}
            with torch.no_grad():
                out = run_model(model, batch)
            found = "relief_features" in out and bool(out["relief_found"][0])
            rec = {"format": CACHE_FORMAT, "sequence": sample["sequence"], "time": sample["time"], "found": found}
            if found:
                rec.update(features=out["relief_features"][0].half(),
                           plane=out["relief_plane"][0],
                           ele_gt=batch["ele_gt"][0].float(), valid=batch["valid"][0].bool())
            with atomic_open(path, "wb") as f:
                torch.save(rec, f)
            done += 1
            el = time.perf_counter() - t_start
            log(f"cache {i + 1}/{len(dataset)} {sample['sequence']} {sample['time']}: "
                f"{'relief found' if found else 'no relief (left out)'} in {time.perf_counter() - t0:.1f} s "
                f"({el / done:.1f} s/frame)", flush=True)
        files.append(path)
    return files


def _batch(recs, mirror: bool = False):
    x = torch.stack([r["features"].float() for r in recs])
    y = torch.stack([r["ele_gt"] - r["plane"] for r in recs])
    v = torch.stack([r["valid"] for r in recs])
    if mirror:
        x, y, v = x.flip(-1), y.flip(-1), v.flip(-1)
    return x, y, v


def head_loss(head, x, y, v):
    """(loss, L1 cm) of ``head`` on features x [B, F, nz, nx], target y, valid cells v."""
    shape, b = head(x)
    n = v.sum().clamp_min(1)
    err = (shape - y).abs()
    l1 = (err * v).sum() / n
    nll = ((err.detach() / b + b.log()) * v).sum() / n
    return l1 + NLL_WEIGHT * nll, float(l1.detach())


@torch.no_grad()
def validate(head, recs) -> float:
    """The mean over ``recs`` of each frame's AAE (cm) of plane + shape."""
    head.eval()
    errs = []
    for r in recs:
        x, y, v = _batch([r])
        if bool(v.any()):
            shape, _ = head(x)
            errs.append(float((shape - y).abs()[v].mean()))
    return sum(errs) / max(len(errs), 1)


def _cache_datasets(roots, out: Path, mono, cfg, mono_desc: str, sources, log):
    """(the sources parsed, [(dataset index, record)] of the frames whose relief was found, the
    seconds it took): ``build_cache`` over the ``train`` split of every dataset of ``roots``."""
    from ..data.manifest import nominal_camera_height
    from ..eval.geometry import sweep_samples
    from ..model.multiview_sweep import check_cache_settings
    from ..model.sweep_plane import SweepPlaneGeometry
    from .multiview import load_records, mono_fingerprint

    image_size = tuple(cfg.data.input_size)  # the mono net's input
    cfg.data.image_scale = 1.0  # the sweep matches the full-resolution frame; the mono net gets it resized
    files, t0 = [], time.perf_counter()
    for k, root in enumerate(roots):
        model = SweepPlaneGeometry(mono, image_size, sources, nominal_camera_height(root),
                                   relief_head="none", readout="relief").eval()
        sources = model.sources  # parsed and checked
        folder = out / "cache" / f"data{k}"
        check_cache_settings(folder, _cache_settings(root, "train", sources, mono_desc, mono_fingerprint(mono)))
        dataset = sweep_samples(root, cfg, "train", model.sweep)
        log(f"caching {len(dataset)} frames of {root} under {folder}", flush=True)
        files += [(k, f) for f in build_cache(model, dataset, folder, log=log)]
    loaded = zip(files, load_records([f for _, f in files], CACHE_FORMAT, "relief-head"))
    return sources, [(k, r) for (k, _), r in loaded if r["found"]], time.perf_counter() - t0


def _held_out(pairs, val_drives: int):
    """(training records, validation records, the held-out drives' names): the first
    ``val_drives`` drives (dataset index, name) held out; two datasets may name drives alike."""
    drives = sorted({(k, r["sequence"]) for k, r in pairs})
    held = set(drives[:val_drives])
    train = [r for k, r in pairs if (k, r["sequence"]) not in held]
    if not train:
        raise ValueError(f"no training frame with a relief left after holding out {val_drives} drive(s) of "
                         f"{len(drives)}")
    return train, [r for k, r in pairs if (k, r["sequence"]) in held], [f"data{k}/{s}" for k, s in sorted(held)]


def _epoch(head, opt, sched, recs, batch_size: int, gen) -> float:
    """One pass over ``recs`` in a shuffled order, each batch mirrored with probability one half;
    returns the mean of the batches' L1 (cm)."""
    head.train()
    perm = torch.randperm(len(recs), generator=gen).tolist()
    tot, n = 0.0, 0
    for i in range(0, len(perm), batch_size):
        x, y, v = _batch([recs[j] for j in perm[i:i + batch_size]], bool(torch.rand((), generator=gen) < 0.5))
        loss, l1 = head_loss(head, x, y, v)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        tot, n = tot + l1, n + 1
    return tot / n


def train_relief_head(data_root, out, sources=("right",), geometry: str | None = "shipped", epochs: int = 30,
                      batch_size: int = 8, lr: float = 2e-3, weight_decay: float = 1e-4, val_drives: int = 2,
                      seed: int = 0, resume: bool = False, extra_data=(), argv=None, log=print) -> dict:
    """Cache, then train the relief head (see the module docstring); returns the run's summary.
    ``data_root`` and ``extra_data`` (more datasets): their ``train`` splits."""
    from ..fileio import atomic_open, atomic_write_json
    from ..model.relief_head import ReliefHead, save_relief_head
    from .multiview import load_mono

    out = Path(out)
    last = out / "checkpoints" / "last.pt"
    if last.is_file() and not resume:
        raise FileExistsError(f"{out} already holds a run ({last}); give --resume to continue it, or another --out")
    if resume and not last.is_file():
        raise FileNotFoundError(f"{out}: nothing to resume (no {last})")
    last.parent.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    mono, cfg, mono_desc, _ = load_mono(geometry)
    roots = (data_root, *extra_data)
    sources, pairs, cache_s = _cache_datasets(roots, out, mono, cfg, mono_desc, sources, log)
    train_recs, val_recs, held = _held_out(pairs, val_drives)
    log(f"cache ready ({cache_s:.0f} s): {len(train_recs)} training frames, {len(val_recs)} validation frames "
        f"(held out: {', '.join(held)})", flush=True)

    head = ReliefHead()
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=weight_decay)
    total = epochs * math.ceil(len(train_recs) / batch_size)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s, total) / max(total, 1))))
    epoch, history, best = 0, [], None
    if resume:
        ck = torch.load(last, weights_only=True)
        if ck.get("sources") != list(sources):
            raise ValueError(f"{out} was trained with sources {ck.get('sources')}, not {list(sources)}")
        head.load_state_dict(ck["head"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        epoch, history, best = ck["epoch"], ck["history"], ck["best"]
        log(f"resumed {out} at epoch {epoch}", flush=True)
    meta = {"sources": list(sources), "geometry": mono_desc, "data": [str(r) for r in roots],
            "train_frames": len(train_recs), "val_frames": len(val_recs), "val_drives": held, "lr": lr,
            "batch_size": batch_size, "epochs": epochs, "seed": seed, "cache_seconds": cache_s, "argv": argv}
    gen = torch.Generator()
    while epoch < epochs:
        t_ep = time.perf_counter()
        gen.manual_seed(seed + 1000 + epoch)  # a resumed run draws what the uninterrupted one would
        train_l1 = _epoch(head, opt, sched, train_recs, batch_size, gen)
        val = validate(head, val_recs) if val_recs else train_l1
        epoch += 1
        history.append({"epoch": epoch, "train_l1_cm": train_l1, "val_aae_cm": val,
                        "seconds": time.perf_counter() - t_ep})
        improved = best is None or val < best["val_aae_cm"]
        if improved:
            best = {"epoch": epoch, "val_aae_cm": val}
            save_relief_head(head, out / HEAD_FILE, {**meta, "best": best, "history": history})
        with atomic_open(last, "wb") as f:
            torch.save({"head": head.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                        "epoch": epoch, "history": history, "best": best, "sources": list(sources)}, f)
        log(f"epoch {epoch}/{epochs}: train L1 {train_l1:.4f} cm, validation AAE {val:.4f} cm"
            f"{' *' if improved else ''} ({history[-1]['seconds']:.1f} s)", flush=True)
    summary = {**meta, "epochs_done": epoch, "best": best, "history": history, "head": str(out / HEAD_FILE)}
    atomic_write_json(out / "run.json", summary)
    return summary


__all__ = ["train_relief_head", "build_cache", "head_loss", "validate", "CACHE_FORMAT"]
