"""Hashes of the outputs a refactor must not change, on a fixed seed.

    python studies/same_outputs.py OUT [--src SRC] > hashes.json
    python studies/same_outputs.py --compare before.json after.json

Runs, with ``SRC`` (a checkout's ``src``; default: the installed bevgs) first on the path:
``bevgs synth`` (2 sequences), ``bevgs eval`` (the shipped model; with ``--track-plane``; the
car-plane and sweep baselines), ``bevgs map`` (plain and with ``--track-plane``) and ``bevgs
reconstruct`` (a camera file; an RSRD frame with ``--track-plane``), each on one thread, and
prints the SHA-256
of every file ``synth`` wrote, of each ``metrics.json`` (timing keys removed), of ``map.npy``
and the figures of ``summary.json``, and of each ``elevation.npy``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

#: Keys of metrics.json / summary.json that are wall-clock measurements, not results.
TIMING_WORDS = ("time", "seconds", "per_frame_s", "elapsed", "fps", "s_per", "wall", "date", "version",
                "command", "path", "root", "out", "ckpt", "model", "data", "checkpoint", "memory", "timings",
                "source", "view", "rss")


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in sorted(obj.items()) if not any(w in k.lower() for w in TIMING_WORDS)}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def json_hash(path: Path, drop=()) -> str:
    data = {k: v for k, v in _strip(json.loads(path.read_text())).items() if k not in drop}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def bevgs(src: str | None, *args) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")  # one thread: the same float sums whatever the machine
    if src:
        env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, "-c", "import sys; from bevgs.cli import main; sys.exit(main())", *map(str, args)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"bevgs {' '.join(map(str, args))} failed ({res.returncode}):\n{res.stderr[-3000:]}")


def _has_option(src: str | None, command: str, option: str) -> bool:
    env = dict(os.environ)
    if src:
        env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run([sys.executable, "-c", "import sys; from bevgs.cli import main; sys.exit(main())",
                          command, "--help"], env=env, capture_output=True, text=True)
    return option in res.stdout


def run(out: Path, src: str | None) -> dict:
    out.mkdir(parents=True, exist_ok=False)
    syn = out / "syn"
    hashes: dict[str, str] = {}
    # the texture filter came after the refactors; "fade" is the data before it
    extra = ("--texture-filter", "fade") if _has_option(src, "synth", "--texture-filter") else ()
    bevgs(src, "synth", syn, "--sequences", 2, "--frames", 6, "--chunk", 3, "--test-fraction", 0.5, "--seed", 31,
          *extra)
    for p in sorted(syn.rglob("*")):
        if p.is_file():
            key = f"synth/{p.relative_to(syn)}"
            # synth.json: the settings, less the texture filter's own key
            hashes[key] = json_hash(p, drop=("texture_filter",)) if p.name == "synth.json" else sha(p)
    common = ("--data", syn, "--limit", 3, "--threads", 1, "--no-examples")
    for name, extra in (("shipped", ()), ("shipped_track", ("--track-plane",)),
                        ("car_plane", ("--baseline", "car-plane")),
                        ("sweep_right", ("--baseline", "sweep", "--sources", "right"))):
        bevgs(src, "eval", *common, "--out", out / f"eval_{name}", *extra)
        hashes[f"eval/{name}/metrics.json"] = json_hash(out / f"eval_{name}" / "metrics.json")
    seq = sorted(p.name for p in (syn / "train").iterdir())[0]
    for name, extra in (("plain", ()), ("track", ("--track-plane",))):
        bevgs(src, "map", "--data", syn, "--sequence", seq, "--out", out / f"map_{name}", "--threads", 1, *extra)
        hashes[f"map/{name}/map.npy"] = sha(out / f"map_{name}" / "map.npy")
        hashes[f"map/{name}/summary.json"] = json_hash(out / f"map_{name}" / "summary.json")
    image = sorted((syn / "train" / seq / "left_half").iterdir())[2]
    date = seq[:10].replace("-", "")
    calib = next((syn / "calib").glob(f"*{date}*"))
    index = next(p for p in sorted((syn / "filenames").rglob("*.pkl"))
                 if image.stem in str(pickle.loads(p.read_bytes())))
    bevgs(src, "reconstruct", image, "--camera", Path(__file__).resolve().parents[1] / "examples" / "camera.yaml",
          "--out", out / "rec_camera", "--video-frames", 2)
    bevgs(src, "reconstruct", image, "--calib", calib, "--index", index, "--track-plane",
          "--out", out / "rec_track", "--video-frames", 2)
    for name in ("camera", "track"):
        hashes[f"reconstruct/{name}/elevation.npy"] = sha(out / f"rec_{name}" / "elevation.npy")
    return hashes


def compare(a: Path, b: Path) -> int:
    ha, hb = json.loads(a.read_text()), json.loads(b.read_text())
    bad = sorted(k for k in set(ha) | set(hb) if ha.get(k) != hb.get(k))
    for k in bad:
        print(f"differs: {k}")
    print(f"{len(set(ha) & set(hb)) - len([k for k in bad if k in ha and k in hb])} of {len(set(ha) | set(hb))} identical")
    return 1 if bad else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="?", type=Path)
    ap.add_argument("--src", help="a checkout's src folder, first on the path")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    args = ap.parse_args()
    if args.compare:
        return compare(*args.compare)
    if args.out is None:
        ap.error("OUT is needed (or --compare BEFORE AFTER)")
    print(json.dumps(run(args.out, args.src), indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
