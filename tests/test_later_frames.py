"""Each frame's shape fused with its drive's later frames' (bevgs.mapping.later, bevgs eval --later-frames)."""

import json
import pickle

import numpy as np
import pytest

from bevgs.cli import main
from bevgs.data.rsrd import load_gt
from bevgs.frames import GEOMETRY_GRID, elevation_to_y, valid_elevation_mask
from bevgs.infer.drive import drive_from_dataset
from bevgs.mapping.placement import FramePlacement
from bevgs.mapping.later import PlacedFrame, carry, fuse_later_frames, level
from bevgs.metrics.geometry import relief


def _sequence(root) -> str:
    test = sorted((root / "filenames" / "test").glob("*.pkl"))[0]
    return pickle.loads(test.read_bytes())[0]["path"].split("/", 1)[1]


@pytest.fixture(scope="module")
def gt_frames(synth_root):
    """(placed frames of the GT, valid masks) of the first sequence's four frames, with a 3 cm
    bump on the road added to each frame's GT where it lies in the world (placed by the records)."""
    drive = drive_from_dataset(synth_root, _sequence(synth_root))
    r0 = drive.frames[0].record
    origin = (r0["lon"], r0["lat"], r0["alt"] / 1000.0)
    x, z = GEOMETRY_GRID.centres()

    def world(f, elevation):
        pl = FramePlacement.of(f.record, drive.R_l2c, drive.T_l2c, origin)
        return pl.to_enu(np.stack([x, elevation_to_y(elevation), z], -1))

    centre = world(drive.frames[0], np.zeros(x.shape))[np.abs(z - 6.0) < 0.015][32]
    out, masks = [], []
    for f in drive.frames:
        gt, mask = load_gt(f.gt)
        valid = valid_elevation_mask(gt, mask)
        filled = np.where(valid, gt, np.nanmedian(gt[valid]))
        d2 = ((world(f, filled)[..., :2] - centre[:2]) ** 2).sum(-1)
        filled = filled + 3.0 * np.exp(-d2 / (2 * 0.25 ** 2))
        out.append(PlacedFrame(filled.astype(np.float32), np.full(gt.shape, 0.5, np.float32), f.record,
                               drive.R_l2c, drive.T_l2c))
        masks.append(valid)
    return out, masks


def test_a_later_frame_s_gt_shape_carried_and_levelled_is_the_frame_s_own(gt_frames):
    """The synthetic GT is one surface (and the bump one, placed by the same exact records): the
    next frame's shape, carried through the records onto this frame's cells and levelled, is
    this frame's own where both see the road."""
    frames, masks = gt_frames
    own = relief(frames[0].elevation, masks[0])
    later = relief(frames[1].elevation, masks[1])
    c = carry(frames[0], frames[1], later)
    both = c.seen & masks[0]
    assert both.sum() > 2000
    # the later frame, further along, sees every shared cell nearer
    assert np.all(c.z[both] < GEOMETRY_GRID.centres()[1][both] - 0.5)
    w = np.ones(own.shape)
    c.shape = np.where(both, c.shape, np.nan)
    levelled = level(c, np.nan_to_num(own), w, w)
    d = (levelled - own)[both]
    assert np.abs(d).mean() < 0.05 and abs(np.median(d)) < 0.02  # cm
    assert np.ptp(own[both]) > 2.5  # the bump is among the shared cells


def test_fusion_restores_a_shrunk_far_field_and_keeps_the_frame_s_plane(gt_frames):
    """Frame 0 predicts its GT's plane with half its shape; frame 1 predicts its GT whole (where
    it is valid), 2 cm higher and tilted. With a steep distance factor frame 0's far cells take frame 1's shape
    whole, levelled (neither the offset nor the tilt comes through), and its plane stays."""
    frames, masks = gt_frames
    gt0 = frames[0].elevation.astype(np.float64)
    shape0 = relief(gt0, np.ones(gt0.shape, bool))
    plane0 = gt0 - shape0
    x, z = GEOMETRY_GRID.centres()
    half = PlacedFrame((plane0 + 0.5 * shape0).astype(np.float32), frames[0].uncertainty, frames[0].record,
                       frames[0].R_l2c, frames[0].T_l2c)
    tilted = PlacedFrame(np.where(masks[1], frames[1].elevation + 2.0 + 0.8 * x + 0.5 * z, np.nan).astype(np.float32),
                         frames[1].uncertainty, frames[1].record, frames[1].R_l2c, frames[1].T_l2c)  # NaN: not seen
    alone, fused = (fuse_later_frames([half, tilted], n, power=40.0, times=["a", "b"])[0] for n in (0, 1))
    assert alone.later == [] and np.array_equal(alone.elevation, half.elevation)
    assert [t["time"] for t in fused.later] == ["b"] and fused.later[0]["shared_cells"] > 2000
    seen = carry(half, tilted, relief(tilted.elevation, masks[1])).seen & masks[0]
    # frame 0's own shape was half the GT's: where frame 1 sees the road, the fused shape is the GT's whole
    truth, got = relief(gt0, seen)[seen], relief(fused.elevation, seen)[seen]
    assert np.ptp(truth) > 2.5
    assert np.polyfit(truth, got, 1)[0] == pytest.approx(1.0, abs=0.03)
    assert np.abs(got - truth).mean() < 0.05
    near = ~seen & (z < 3.0)  # cells frame 1 does not see keep frame 0's own heights
    assert np.abs(fused.elevation - half.elevation)[near].max() < 0.2
    # the plane is frame 0's: the mean height over the grid moves by far less than frame 1's 2 cm offset
    assert abs(float(np.mean(fused.elevation - half.elevation))) < 0.2
    # a cell two frames measured is known better than by one
    assert np.median(fused.uncertainty[seen]) < np.median(half.uncertainty[seen])


def test_later_frames_must_be_a_count(gt_frames):
    with pytest.raises(ValueError, match="0 or more"):
        fuse_later_frames(gt_frames[0], -1)


def test_eval_with_later_frames_says_what_it_took(synth_root, tmp_path, capsys):
    """The test split's one chunk: its first frame takes the second, the last takes none;
    metrics.json keeps the frames' own scores beside the fused ones."""
    out = tmp_path / "ev"
    assert main(["eval", "--data", str(synth_root), "--baseline", "sweep", "--sources", "right", "--sweep-readout",
                 "relief", "--later-frames", "2", "--out", str(out), "--no-examples", "--threads", "1"]) == 0
    r = json.loads((out / "metrics.json").read_text())
    lf = r["later_frames"]
    assert lf["max_frames"] == 2 and lf["n_frames_with_later"] == 1 and len(lf["frames_without_later"]) == 1
    first, last = lf["frames"]
    assert first["later"][0]["time"] == last["time"] and last["later"] == []
    assert last["time"] == lf["frames_without_later"][0]
    assert set(lf["before"]) >= {"aae_cm", "relief_gain", "relief_corr", "spearman_rho"}
    assert "later frame" in r["label"]
    assert "later frames: up to 2 per frame, taken on 1 of 2 frames" in capsys.readouterr().out
    alone = tmp_path / "alone"
    assert main(["eval", "--data", str(synth_root), "--baseline", "sweep", "--sources", "right", "--sweep-readout",
                 "relief", "--out", str(alone), "--no-examples", "--threads", "1"]) == 0
    a = json.loads((alone / "metrics.json").read_text())
    assert lf["before"]["aae_cm"] == pytest.approx(a["aae_cm"], abs=1e-9)
    rows = (out / "per_sample.csv").read_text().splitlines()
    arows = (alone / "per_sample.csv").read_text().splitlines()
    assert rows[0] == arows[0] and rows[2] == arows[2]  # the last frame took nothing: its row is unchanged
    assert rows[1] != arows[1]


@pytest.mark.parametrize("extra, message", [
    (["--baseline", "car-plane", "--plane", "track"], "plane's sd"),
    (["--baseline", "warp"], "novel views"),
    (["--sources", "right", "--novel-views"], "drop --novel-views"),
])
def test_later_frames_refuses_what_it_cannot_fuse(synth_root, tmp_path, capsys, extra, message):
    assert main(["eval", "--data", str(synth_root), *extra, "--later-frames", "1", "--out", str(tmp_path / "o")]) == 2
    assert message in capsys.readouterr().err


def test_the_shipped_model_s_geometry_alone_is_fused(synth_root, tmp_path, capsys):
    """One image per frame (no --sources): the full model's geometry is scored, fused, without novel views."""
    out = tmp_path / "mono"
    assert main(["eval", "--data", str(synth_root), "--later-frames", "1", "--out", str(out), "--no-examples",
                 "--threads", "1"]) == 0
    r = json.loads((out / "metrics.json").read_text())
    assert r["later_frames"]["n_frames_with_later"] == 1 and "right" not in r
    assert "geometry alone" in capsys.readouterr().out


@pytest.mark.slow
def test_compare_adds_a_fused_row_beside_each_sweep_row(synth_root, tmp_path):
    out = tmp_path / "cmp"
    assert main(["compare", "--data", str(synth_root), "--out", str(out), "--baselines", "car-plane,sweep",
                 "--sweep-sources", "right", "--later-frames", "2", "--no-examples"]) == 0
    rows = json.loads((out / "comparison.json").read_text())["rows"]
    assert [r["name"] for r in rows] == ["car-plane", "sweep-right", "sweep-right+later2"]
    assert "later frame" in rows[2]["label"] and "later frame" not in rows[1]["label"]
    assert rows[2]["aae_cm"] != rows[1]["aae_cm"]
