"""Training the multi-view geometry's head (``bevgs.model.multiview``) on a cache.

The mono net is frozen and the sweep has no parameters, so what the head reads of a frame
never changes: for each training frame, ``build_cache`` computes ONCE the mono outputs
(elevation, uncertainty), the prior, and the sweep's features for every source the frame
has (matched as ``SweepRoad`` matches: ``bevgs.model.multiview``) and stores them, float16, in one file
per frame under ``RUN/cache/`` (written atomically; ``cache/settings.json`` records the
sweep's settings, the mono net and the data, and a cache of other settings is refused;
frames already cached are skipped, so an interrupted run resumes). ``train_head`` then
trains the head alone for many epochs on the cache:

* source dropout: each source a frame has is left out with probability ``drop`` (per
  sample and epoch), so one model serves every combination of sources;
* loss: smooth L1 (``SMOOTH_L1_BETA_CM``) of the elevation on the valid GT cells + ``ce_weight`` x the
  cross-entropy of the fused distribution at the GT's bin (a sharp, calibrated spread);
* AdamW, cosine decay of the LR to a twentieth, a checkpoint per epoch
  (``checkpoints/epoch_NNN.pt``, ``last.pt``: what ``--resume`` reads) and ``best.pt``
  (the lowest validation AAE, the mean over the source sets of ``VAL_SETS`` with a source, on the
  first ``val_drives`` drives, held out of training);
* progress printed per epoch, and the curves in the checkpoint (``history``).

Frames are taken drive by drive in rounds (the middle frame of every drive first, then
outwards), so that ``limit`` frames span all the drives.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from ..model import multiview as MV
from ..model import multiview_sweep as MVS

#: Source sets the validation AAE is averaged over (those of the ablation table).
VAL_SETS = ((), ("right",), ("prev",), ("right", "prev"), ("right", "prev", "next"))
CACHE_FORMAT = "bevgs-mv-cache-1"
#: The smooth L1's quadratic zone (cm): errors of a few mm are what is left to learn, so the
#: loss is L1 (the AAE) past a millimetre.
SMOOTH_L1_BETA_CM = 0.1


def load_mono(geometry: str | None, device="cpu"):
    """(mono net, its Config, a description): ``shipped`` / None: the shipped model's geometry
    branch; else a geometry run or checkpoint (a bevgs geometry net)."""
    from ..model import load_model

    if geometry in (None, "shipped"):
        loaded = load_model(None, device=device)
        net, desc = loaded.model.geometry, f"shipped: {loaded.path}"
    else:
        loaded = load_model(geometry, device=device, branch="geometry")
        if loaded.arch == "multiview":
            raise ValueError(f"{geometry}: a multi-view run; give a mono geometry run (or 'shipped')")
        net, desc = loaded.model, f"geometry run: {loaded.path}"
    arch = "bevgs" if geometry in (None, "shipped") else loaded.arch
    return net.eval(), loaded.config, desc, arch


def mono_fingerprint(net) -> str:
    """A short fingerprint of the mono net's weights (sum and sum of squares)."""
    with torch.no_grad():
        s = sum(float(p.double().sum()) for p in net.state_dict().values() if p.is_floating_point())
        q = sum(float((p.double() ** 2).sum()) for p in net.state_dict().values() if p.is_floating_point())
    return f"{s:.6e}/{q:.6e}"


def frame_order(dataset) -> list[int]:
    """Indices of ``dataset`` (an RSRDDataset) drive by drive in rounds: the middle frame of
    every drive, then outwards, so that a prefix spans all the drives."""
    by_seq: dict[str, list[int]] = {}
    for i, fr in enumerate(dataset.frames):
        by_seq.setdefault(fr.sequence, []).append(i)
    ranked = {}
    for s, idx in by_seq.items():
        n = len(idx)
        mid = (n - 1) / 2
        ranked[s] = sorted(idx, key=lambda i, idx=idx, mid=mid: (abs(idx.index(i) - mid), idx.index(i)))
    order, r = [], 0
    while any(r < len(v) for v in ranked.values()):
        for s in sorted(ranked):
            if r < len(ranked[s]):
                order.append(ranked[s][r])
        r += 1
    return order


def open_frames(data_root, split: str, cfg, sources):
    """The split at full resolution with the views of ``sources``."""
    from ..data.rsrd import RSRDDataset

    dc = dataclasses.replace(cfg.data, image_scale=1.0, with_prev="prev" in sources, with_next="next" in sources)
    return RSRDDataset(data_root, split=split, config=dc)


def batch_of(sample: dict) -> dict:
    return {k: (v[None] if torch.is_tensor(v) else [v]) for k, v in sample.items()}


def build_cache(model: MV.MultiViewGeometry, dataset, indices, folder: Path, settings: dict,
                log=print) -> list[Path]:
    """Cache the head's inputs of ``dataset``'s frames ``indices`` under ``folder`` (see the
    module docstring); returns the frames' files, in order."""
    from ..fileio import atomic_open

    MVS.check_cache_settings(folder, settings)
    files, t_start, done = [], time.perf_counter(), 0
    for n, i in enumerate(indices):
        fr = dataset.frames[i]
        path = folder / MVS.cache_name(fr.sequence, fr.record["time"])
        files.append(path)
        if path.is_file():
            continue
        t0 = time.perf_counter()
        b = batch_of(dataset[i])
        image, K, Rv, Rl = b["image"].float(), b["K"].float(), b["R_vert2cam"].float(), b["R_l2c"].float()
        mono, sd = model.mono_prediction(image, K, Rv, Rl)
        prior = model.prior(Rl, Rv)
        feats = MVS.sweep_features(image, K, Rv, prior, b, model.sources, model.offsets)
        rec = {"format": CACHE_FORMAT, "sequence": fr.sequence, "time": fr.record["time"],
               "mono": mono[0].half(), "mono_sd": sd[0].half(), "prior": prior[0], "ele_gt": b["ele_gt"][0].float(),
               "valid": b["valid"][0].bool(), "sweep": MVS.pack_features(feats)}
        with atomic_open(path, "wb") as f:
            torch.save(rec, f)
        done += 1
        el = time.perf_counter() - t_start
        have = [s for s in model.sources if feats[s] is not None]
        log(f"cache {n + 1}/{len(indices)} {fr.sequence} {fr.record['time']}: {'+'.join(have) or 'no source'} "
            f"in {time.perf_counter() - t0:.1f} s ({el / done:.1f} s/frame computed)", flush=True)
    return files


def load_records(files, fmt: str = CACHE_FORMAT, kind: str = "multi-view") -> list[dict]:
    """The cached records of ``files``, each checked to be of format ``fmt`` (a ``kind`` cache)."""
    recs = []
    for f in files:
        r = torch.load(f, weights_only=True)
        if r.get("format") != fmt:
            raise ValueError(f"{f}: not a {kind} cache file of format {fmt}")
        recs.append(r)
    return recs


def collate(recs: list[dict], sources, drop: float = 0.0, generator=None) -> dict:
    """Cached records -> a batch for ``MV.fuse``: mono, mono_sd, prior, ele_gt [B, nz, nx],
    valid, and slots {source: features or None} with each present source left out with
    probability ``drop`` per sample (and the sources not in ``sources`` left out)."""
    B = len(recs)
    mono = torch.stack([r["mono"].float() for r in recs])
    out = {"mono": mono, "mono_sd": torch.stack([r["mono_sd"].float() for r in recs]),
           "prior": torch.stack([r["prior"].float() for r in recs]),
           "ele_gt": torch.stack([r["ele_gt"] for r in recs]), "valid": torch.stack([r["valid"] for r in recs])}
    per_frame, planes, found = [], [], []
    for r in recs:
        f = MVS.unpack_features(r["sweep"], sources)
        if drop > 0:
            for s in MVS.SLOTS:
                if f[s] is not None and float(torch.rand((), generator=generator)) < drop:
                    f[s] = None
        per_frame.append(f)
        # the sweep's best plane of this frame's sources: computed once per frame and subset
        key = tuple(s for s in MVS.SLOTS if f[s] is not None)
        memo = r.setdefault("_planes", {})
        if key not in memo:
            one = MVS.stack_slots([f], 1, MVS.N_BINS, out["prior"][:1])
            pl = MV.sweep_plane(one, MVS.default_offsets())
            memo[key] = (torch.zeros(1, *out["prior"].shape[1:]), torch.zeros(1, dtype=torch.bool)) if pl is None \
                else pl
        planes.append(memo[key][0])
        found.append(memo[key][1])
    out["slots"] = MVS.stack_slots(per_frame, B, MVS.N_BINS, out["prior"])
    out["plane"] = (torch.cat(planes), torch.cat(found))
    return out


def head_loss(out: dict, batch: dict, offsets: torch.Tensor, ce_weight: float) -> tuple[torch.Tensor, dict]:
    """Smooth L1 (cm) on the valid cells + ``ce_weight`` x the cross-entropy at the GT's bin."""
    v = batch["valid"]
    if not bool(v.any()):
        z = out["elevation"].sum() * 0
        return z, {"l1": 0.0, "ce": 0.0}
    l1 = F.smooth_l1_loss(out["elevation"][v], batch["ele_gt"][v], beta=SMOOTH_L1_BETA_CM)
    step = float(offsets[1] - offsets[0])
    rel = batch["ele_gt"] - batch["prior"]
    idx = ((rel - float(offsets[0])) / step + 0.5).floor().clamp(0, offsets.numel() - 1).long()
    nll = -out["log_p"].gather(1, idx[:, None])[:, 0]
    ce = nll[v].mean()
    return l1 + ce_weight * ce, {"l1": float(l1.detach()), "ce": float(ce.detach())}


@torch.no_grad()
def validate(model: MV.MultiViewGeometry, recs: list[dict], sets=VAL_SETS) -> dict:
    """AAE (cm, per frame over its valid cells, averaged) of each source set on ``recs``."""
    model.head.eval()
    res = {}
    for srcs in sets:
        srcs = tuple(s for s in srcs if s in model.sources)
        errs = []
        for r in recs:
            b = collate([r], srcs)
            out = MV.fuse(model.head, b["slots"], b["mono"], b["mono_sd"], b["prior"], model.offsets, b["plane"])
            v = b["valid"]
            if bool(v.any()):
                errs.append(float((out["elevation"][v] - b["ele_gt"][v]).abs().mean()))
        res["+".join(srcs) or "mono"] = sum(errs) / max(len(errs), 1)
    return res


def train_multiview(data_root, out, geometry: str | None = "shipped", sources=MVS.SLOTS, epochs: int = 30,
                    limit: int | None = None, resume: bool = False, batch_size: int = 4, lr: float = 2e-3,
                    weight_decay: float = 1e-4, drop: float = 0.4, ce_weight: float = 0.1, val_drives: int = 2,
                    width: int = 48, blocks: int = 5, seed: int = 0, patience: int | None = None,
                    argv=None, log=print) -> dict:
    """Cache, then train the head (see the module docstring). Returns a summary dict."""
    from ..data.manifest import nominal_camera_height
    from ..fileio import atomic_write_json
    from ..model.checkpoint import LAST, checkpoint_dir, epoch_checkpoint, load_checkpoint, save_checkpoint

    out = Path(out)
    sources = MV.SW.parse_sources(sources)
    last = checkpoint_dir(out) / LAST
    ck = None
    if resume:
        if not last.is_file():
            raise FileNotFoundError(f"{out}: nothing to resume (no {last})")
        ck = load_checkpoint(last, branch="geometry")
        opts = ck["meta"]["arch_options"]
        if tuple(opts["sources"]) != sources:
            raise ValueError(f"{out} was trained with sources {opts['sources']}, not {list(sources)}")
        geometry = ck["meta"]["geometry"]
    elif last.is_file():
        raise FileExistsError(f"{out} already holds a run ({last}); give --resume to continue it, or another --out")
    torch.manual_seed(seed)
    mono, cfg, mono_desc, mono_arch = load_mono(geometry)
    height = nominal_camera_height(data_root)
    model = MV.MultiViewGeometry(mono, sources=sources, width=width, blocks=blocks, height=height)
    if ck is not None:
        model.load_state_dict(ck["model"])
    dataset = open_frames(data_root, "train", cfg, sources)
    order = frame_order(dataset)
    if limit:
        order = order[:limit]
    seqs = sorted({fr.sequence for fr in dataset.frames})
    held = set(seqs[:val_drives])
    settings = {"format": CACHE_FORMAT, "sweep": MVS.SWEEP_SETTINGS, "sweep_code": MVS.sweep_code_fingerprint(),
                "sources": list(sources),
                "mono": mono_fingerprint(mono), "camera_height_m": height,
                "data_root": str(Path(data_root).resolve()), "split": "train"}
    t0 = time.perf_counter()
    log(f"caching {len(order)} frames ({len(seqs)} drives, {len(held)} held out: {sorted(held)}) under "
        f"{out / 'cache'}", flush=True)
    files = build_cache(model, dataset, order, out / "cache", settings, log=log)
    cache_s = time.perf_counter() - t0
    recs = load_records(files)
    train_recs = [r for r in recs if r["sequence"] not in held]
    val_recs = [r for r in recs if r["sequence"] in held]
    log(f"cache ready ({cache_s:.0f} s): {len(train_recs)} training frames, {len(val_recs)} validation frames",
        flush=True)
    params = [p for p in model.head.parameters()]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    steps_per_epoch = max(1, math.ceil(len(train_recs) / batch_size))
    total = epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s, total) / max(total, 1))))
    epoch, step, history, best, train_s = 0, 0, [], None, 0.0
    if ck is not None:
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        epoch, step, history = ck["epoch"], ck["step"], ck.get("history", [])
        best, train_s = ck["meta"].get("best"), ck.get("train_time_s") or 0.0
        log(f"resumed {out} at epoch {epoch}", flush=True)
    meta = {"arch": "multiview", "arch_options": {**model.options(), "mono_arch": mono_arch}, "geometry": geometry,
            "geometry_source": mono_desc, "data_root": str(data_root), "frames_cached": len(order),
            "train_frames": len(train_recs), "val_frames": len(val_recs), "val_drives": sorted(held),
            "drop": drop, "ce_weight": ce_weight, "lr": lr, "batch_size": batch_size, "epochs": epochs,
            "cache_seconds": cache_s, "argv": argv}
    gen = torch.Generator().manual_seed(seed + 1)
    stale = 0
    while epoch < epochs:
        t_ep = time.perf_counter()
        model.head.train()
        gen.manual_seed(seed + 1000 + epoch)
        perm = torch.randperm(len(train_recs), generator=gen).tolist()
        tot = {"loss": 0.0, "l1": 0.0, "ce": 0.0}
        for k in range(0, len(perm), batch_size):
            b = collate([train_recs[j] for j in perm[k:k + batch_size]], sources, drop, gen)
            o = MV.fuse(model.head, b["slots"], b["mono"], b["mono_sd"], b["prior"], model.offsets, b["plane"])
            loss, parts = head_loss(o, b, model.offsets, ce_weight)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 5.0)
            opt.step()
            sched.step()
            step += 1
            tot["loss"] += float(loss.detach())
            tot["l1"] += parts["l1"]
            tot["ce"] += parts["ce"]
        n = max(1, math.ceil(len(perm) / batch_size))
        val = validate(model, val_recs) if val_recs else {}
        fused = [v for k, v in val.items() if k != "mono"]  # mono alone is the mono net's, by construction
        score = sum(fused) / len(fused) if fused else -epoch
        epoch += 1
        train_s += time.perf_counter() - t_ep
        entry = {"epoch": epoch, **{k: v / n for k, v in tot.items()}, "val_aae_cm": val, "val_mean_aae_cm": score,
                 "lr": sched.get_last_lr()[0], "seconds": time.perf_counter() - t_ep}
        history.append(entry)
        improved = best is None or score < best["score"]
        if improved:
            best = {"epoch": epoch, "score": score, "val_aae_cm": val}
            stale = 0
        else:
            stale += 1
        payload = {"branch": "geometry", "config": cfg.to_dict(), "model": model.state_dict(),
                   "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "epoch": epoch, "step": step,
                   "history": history, "train_time_s": train_s, "meta": {**meta, "best": best}}
        save_checkpoint(epoch_checkpoint(out, epoch), payload)
        save_checkpoint(last, payload)
        if improved:
            save_checkpoint(checkpoint_dir(out) / "best.pt", payload)
        vtxt = ", ".join(f"{k} {v:.3f}" for k, v in val.items())
        log(f"epoch {epoch}/{epochs}: loss {entry['loss']:.4f} (l1 {entry['l1']:.4f}, ce {entry['ce']:.3f}), "
            f"val AAE cm: {vtxt}; mean {score:.4f}{' *' if improved else ''} ({entry['seconds']:.1f} s)", flush=True)
        if patience is not None and stale >= patience:
            log(f"no better validation for {patience} epochs: stopping", flush=True)
            break
    out.mkdir(parents=True, exist_ok=True)
    summary = {"epochs": epoch, "steps": step, "train_time_s": train_s, "cache_seconds": cache_s, "best": best,
               "frames_cached": len(order), "train_frames": len(train_recs), "val_frames": len(val_recs),
               "sources": list(sources), "geometry": mono_desc, "history": history}
    atomic_write_json(out / "run.json", summary)
    return summary


def fill_sweep_cache(data_root, split: str, folder, sources=MVS.SLOTS, limit: int | None = None,
                     geometry: str | None = "shipped", log=print) -> None:
    """Compute the sweep features of ``split``'s first ``limit`` frames into ``folder``, the
    cache ``bevgs eval --sweep-cache`` reads (the same files the model writes there)."""
    from ..data.manifest import nominal_camera_height

    mono, cfg, _, _ = load_mono(geometry)
    model = MV.MultiViewGeometry(mono, sources=sources, height=nominal_camera_height(data_root))
    folder = Path(folder)
    MVS.check_cache_settings(folder, MVS.eval_cache_settings(data_root, split, model.height))
    ds = open_frames(data_root, split, cfg, sources)
    n = len(ds) if limit is None else min(limit, len(ds))
    for i in range(n):
        t0 = time.perf_counter()
        b = batch_of(ds[i])
        prior = model.prior(b["R_l2c"].float(), b["R_vert2cam"].float())
        path = folder / MVS.cache_name(ds.frames[i].sequence, ds.frames[i].record["time"])
        MVS.cached_sweep_features(path, b["image"].float(), b["K"].float(), b["R_vert2cam"].float(), prior, b,
                                 sources, model.offsets)
        log(f"sweep cache {i + 1}/{n}: {time.perf_counter() - t0:.1f} s", flush=True)


__all__ = ["train_multiview", "build_cache", "collate", "head_loss", "validate", "frame_order", "load_mono",
           "fill_sweep_cache", "VAL_SETS"]
