"""``bevgs synth OUT``: write synthetic roads in RSRD layout."""

from __future__ import annotations

import json

from ..frames import REF_PLANE_Y
from ._types import arg_float, arg_int, arg_limit


def register(sub):
    p = sub.add_parser("synth", help="write synthetic road sequences in the RSRD layout",
                       description="Generate synthetic road sequences (images, calibration, INS index, "
                                   "point clouds, GT) in the exact RSRD on-disk layout. Re-running "
                                   "with the same arguments resumes: finished sequences are kept.")
    p.add_argument("out", help="output dataset root")
    p.add_argument("--sequences", type=arg_int(1, 100000), default=8, help="number of sequences (default 8)")
    p.add_argument("--frames", type=arg_int(1, 100000), default=10, help="frames per sequence, 5 Hz (default 10)")
    p.add_argument("--chunk", type=arg_int(1, 100000), default=5, help="frames per index chunk (default 5)")
    p.add_argument("--test-fraction", type=arg_float(0.0, 1.0), default=0.25, help="share of chunks in the test split")
    p.add_argument("--seed", type=arg_int(0, 2 ** 32 - 1), default=0)
    p.add_argument("--supersample", type=arg_int(1, 8), default=1, help="rays per pixel and axis (anti-aliasing)")
    p.add_argument("--pose", choices=["rest", "free"], default="rest",
                   help="rest (default): the rig is bolted to a car resting on the road (body on the footprint's "
                        "plane, suspension motion, INS = body attitude); free: the earlier model, camera height and "
                        "pitch drawn independently of the road")
    p.add_argument("--camera-height", type=arg_limit("camera_height_m"), default=REF_PLANE_Y,
                   help="the rig's nominal camera height above the road in m (default 1.1, as RSRD)")
    p.add_argument("--height-jitter", type=arg_float(0.0, 0.1), default=None,
                   help="the rig's height is --camera-height +- this many metres per sequence "
                        "(default: 0.02 for --pose free, as RSRD's spread; 0 for --pose rest)")
    p.add_argument("--pitch-range", type=arg_float(0.0, 45.0), nargs=2, default=(16.0, 22.0), metavar=("LO", "HI"),
                   help="degrees down (default 16 22, as RSRD): the camera pitch for --pose free, the range the "
                        "calibration dates' camera mounts are spread over for --pose rest")
    p.add_argument("--focal-length", type=arg_limit("focal_px"), default=None, metavar="PX",
                   help="the cameras' focal length in px at the 960 px width, drawn within +- 5 px per "
                        "calibration date (default 1000, near RSRD's 1004.8): with --pitch-range, another camera "
                        "and mount (a test split for models meant for other cameras)")
    p.add_argument("--no-suspension", action="store_true",
                   help="--pose rest: no suspension pitch, roll or bounce (the body rests exactly on its plane)")
    p.add_argument("--appearance", choices=["rsrd", "wide", "broad"], default="broad",
                   help="broad (default), rsrd: an RSRD-like look; wide: much wider materials, lighting, exposure, white balance, "
                        "noise and blur (for models meant for other cameras); broad: material families (asphalt "
                        "of several gradings, concrete, sealed, patched, worn, fresh), coloured skies, specular "
                        "sun, tone curves, vignetting and a stereo mismatch (for models meant for other renderers)")
    p.add_argument("--ins-noise", type=_ins_noise, default=1.0, metavar="LEVEL",
                   help="errors of the INS records written to the index (lon, lat, alt, yaw, pitch, roll): "
                        "rtk (default): an RTK-grade unit, 1 sigma roll and pitch 0.03 deg, heading 0.1 deg, "
                        "position 1 cm horizontal (east and north) and 2 cm vertical, each drifting slowly "
                        "(first-order Gauss-Markov, time constant 10 s), so consecutive frames differ by a "
                        "fraction of that; off: exact records (the data written before this option); a number: "
                        "the rtk errors times it. The images are the truth at any level; the GT and point clouds "
                        "are binned in the vertical frame each frame's record gives, as RSRD's are; the level is in "
                        "the dataset's synth.json")
    p.add_argument("--texture-filter", choices=["prefilter", "fade"], default="prefilter",
                   help="how the broad look's road texture meets pixels larger than its grain: prefilter "
                        "(default): each noise octave averaged over the pixel's footprint on the road, so distant "
                        "road keeps the fine texture a camera records (and the stereo and temporal sweeps match "
                        "on); fade: octaves faded out where the footprint reaches their size (the data written "
                        "before this option: distant road is smooth). The rsrd and wide looks always fade")
    p.add_argument("--camera", choices=["drawn", "clean"], default="drawn",
                   help="drawn (default): each sequence's camera as its look draws it; clean: the same roads, "
                        "light and exposure through a better camera (read noise 0.0015, no shot noise, no blur, "
                        "JPEG 97), to measure what the camera's quality costs")
    p.add_argument("--no-pcd", action="store_true", help="do not write point clouds")
    p.add_argument("--ascii-pcd", action="store_true", help="write ASCII instead of binary PCD")
    p.add_argument("--workers", type=arg_int(1, 256), default=1,
                   help="sequences rendered at once in separate processes (default 1); the data are the "
                        "same bytes for any number")
    p.set_defaults(func=run)


def _ins_noise(text: str) -> float:
    """argparse type of ``--ins-noise``: rtk, off or a scale factor."""
    import argparse

    from ..data.synth import parse_ins_noise

    try:
        return parse_ins_noise(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def run(args) -> int:
    from tqdm import tqdm

    from ..data.synth import SynthConfig, write_dataset

    if args.sequences < 1 or args.frames < 1 or args.chunk < 1 or args.workers < 1:
        raise ValueError("--sequences, --frames, --chunk and --workers must be positive")
    cfg = SynthConfig(sequences=args.sequences, frames=args.frames, chunk=args.chunk,
                      test_fraction=args.test_fraction, seed=args.seed, supersample=args.supersample,
                      pcd=not args.no_pcd, pcd_binary=not args.ascii_pcd, height_jitter=args.height_jitter,
                      pitch_range=tuple(args.pitch_range), appearance=args.appearance, pose=args.pose,
                      camera_height=args.camera_height, suspension=not args.no_suspension,
                      ins_noise=args.ins_noise, texture_filter=args.texture_filter, camera=args.camera,
                      **({} if args.focal_length is None else {"focal_length": args.focal_length}))
    if not 0 <= cfg.height_jitter <= 0.1:
        raise ValueError("--height-jitter must be within [0, 0.1] m (GT must stay inside +-20 cm)")
    if not 0 < args.pitch_range[0] < args.pitch_range[1] < 45:
        raise ValueError("--pitch-range needs 0 < LO < HI < 45 degrees")
    bar = tqdm(total=cfg.sequences * cfg.frames, desc="synth", unit="frame")

    def progress(done, total, seconds):
        bar.n = done
        bar.refresh()

    stats = write_dataset(args.out, cfg, progress, workers=args.workers)
    bar.n = bar.total
    bar.close()
    print(json.dumps(stats, indent=2))
    print(f"dataset written to {args.out}")
    return 0
