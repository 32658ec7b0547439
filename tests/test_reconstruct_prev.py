"""``bevgs reconstruct --prev IMAGE --sources prev``: the drive's previous frame as a view of
the road plane, its pose from the two frames' INS records (``bevgs.infer.stereo``)."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from bevgs.infer.camera_file import CameraFileError
from bevgs.infer.stereo import plane_sd, plane_values, temporal_pose
from bevgs.model.baselines import plane_coefficients
from bevgs.model.sweep_plane import weigh_planes
from bevgs.sweep import MAX_SOURCE_DISTANCE_M


def _pair(root):
    """(paths of a frame and its previous frame in the first training chunk, their records)."""
    index = sorted((root / "filenames" / "train").glob("*.pkl"))[0]
    records = pickle.loads(index.read_bytes())
    prev, cur = sorted(records, key=lambda r: r["time"])[:2]
    seq = cur["path"].split("/", 1)[1]
    left = root / "train" / seq / "left_half"
    return {"image": left / f"{cur['time']}.jpg", "prev": left / f"{prev['time']}.jpg",
            "right": root / "train" / seq / "right_half" / f"{cur['time']}.jpg",
            "calib": root / "calib" / f"calib_{cur['time'][:8]}_half.pkl", "index": index, "cur": cur,
            "prev_record": prev}


def _dataset_pose(root, time):
    from bevgs.config import DataConfig
    from bevgs.data.rsrd import RSRDDataset

    ds = RSRDDataset(root, "train", DataConfig(image_scale=0.25, with_prev=True))
    (i,) = [i for i, f in enumerate(ds.frames) if f.record["time"] == time]
    sample = ds[i]
    assert bool(sample["has_prev"])
    return sample["prev_R"].double().numpy(), sample["prev_T"].double().numpy()


def _fit(e, mask):
    return plane_coefficients(torch.as_tensor(np.asarray(e, dtype=np.float64))[None], torch.as_tensor(mask)[None])[0].numpy()


def _json(tmp_path, name, record):
    path = tmp_path / name
    path.write_text(json.dumps(record))
    return path


def test_the_previous_frame_s_pose_is_the_dataset_s(synth_root):
    from bevgs.data.rsrd import load_calibration

    f = _pair(synth_root)
    cal = load_calibration(f["calib"])
    pose = temporal_pose(f["cur"], f["prev_record"], cal.R, cal.T, MAX_SOURCE_DISTANCE_M)
    R, T = _dataset_pose(synth_root, f["cur"]["time"])
    np.testing.assert_allclose(pose["R"], R, atol=1e-6)
    np.testing.assert_allclose(pose["T_m"], T, atol=1e-5)
    assert 0.1 < pose["distance_m"] < MAX_SOURCE_DISTANCE_M and pose["time"] == f["prev_record"]["time"]


def test_a_previous_frame_of_another_drive_or_far_away_is_refused(synth_root):
    from bevgs.data.rsrd import load_calibration

    f = _pair(synth_root)
    cal = load_calibration(f["calib"])
    cur, prev = f["cur"], f["prev_record"]
    with pytest.raises(CameraFileError, match="is of the drive 'dense/other' and this frame of"):
        temporal_pose(cur, {**prev, "path": "dense/other"}, cal.R, cal.T, MAX_SOURCE_DISTANCE_M)
    with pytest.raises(CameraFileError, match=r"is \d+\.\d m from this one by their INS records; --sources prev "
                                              r"takes a neighbour closer than 5 m"):
        temporal_pose(cur, {**prev, "lat": prev["lat"] - 1e-4}, cal.R, cal.T, MAX_SOURCE_DISTANCE_M)
    with pytest.raises(CameraFileError, match=r"the previous frame's INS record lacks \['lon'\]"):
        temporal_pose(cur, {k: v for k, v in prev.items() if k != "lon"}, cal.R, cal.T, MAX_SOURCE_DISTANCE_M)
    with pytest.raises(CameraFileError, match="is this frame's own"):
        temporal_pose(cur, dict(cur), cal.R, cal.T, MAX_SOURCE_DISTANCE_M)


def test_the_command_line_refuses_a_previous_frame_it_cannot_place(synth_root, tmp_path, capsys):
    from bevgs.cli import main

    f = _pair(synth_root)
    base = ["reconstruct", str(f["image"]), "--calib", str(f["calib"]), "--out", str(tmp_path / "x")]
    indexed = base + ["--index", str(f["index"])]

    def refused(argv, message):
        assert main(argv) != 0
        assert message in capsys.readouterr().err

    refused(indexed + ["--sources", "prev"], "give its image with --prev")
    refused(indexed + ["--prev", str(f["prev"])], "--prev: the previous frame is a view of --sources prev")
    # a frame of another drive: not in this frame's index, or of another drive in it
    other = sorted((synth_root / "filenames").glob("*/*.pkl"))
    far = next(r for p in other for r in pickle.loads(p.read_bytes()) if r["path"] != f["cur"]["path"])
    refused(indexed + ["--prev", str(f["prev"]), "--prev-time", far["time"], "--sources", "prev"],
            f"no record with time {far['time']!r} (the --prev frame's, --prev-time): the previous frame must be "
            "of this frame's drive")
    both = tmp_path / "both.pkl"
    both.write_bytes(pickle.dumps(pickle.loads(f["index"].read_bytes()) + [far]))
    refused(base + ["--index", str(both), "--prev", str(f["prev"]), "--prev-time", far["time"], "--sources", "prev"],
            f"is of the drive {far['path']!r} and this frame of {f['cur']['path']!r}")
    # INS records: the previous one missing, or one far away
    cur_file = _json(tmp_path, "cur.json", f["cur"])
    with_ins = base + ["--ins", str(cur_file), "--prev", str(f["prev"]), "--sources", "prev"]
    refused(with_ins, "needs the previous frame's INS record: give it with --prev-ins")
    moved = _json(tmp_path, "moved.json", {**f["prev_record"], "lon": f["prev_record"]["lon"] + 1e-4})
    refused(with_ins + ["--prev-ins", str(moved)], "m from this one by their INS records")
    attitude = _json(tmp_path, "attitude.json", {k: f["prev_record"][k] for k in ("yaw", "pitch", "roll")})
    refused(with_ins + ["--prev-ins", str(attitude)], "the previous frame's INS record lacks ['lon', 'lat', 'alt']")
    refused(indexed + ["--prev", str(f["prev"]), "--prev-ins", str(moved), "--sources", "prev"],
            "--prev-ins goes with --ins")
    # a camera file takes --ins for the previous frame's pose alone
    refused(["reconstruct", str(f["image"]), "--camera", str(tmp_path / "camera.yaml"), "--ins", str(cur_file),
             "--out", str(tmp_path / "y")], "with --camera, --ins goes with --sources prev")
    with pytest.raises(SystemExit):
        main(indexed + ["--sources", "prev,next"])
    assert "reconstruct takes --sources right and prev; next needs" in capsys.readouterr().err


def test_the_api_refuses_a_previous_frame_without_its_record(synth_root):
    import bevgs

    f = _pair(synth_root)
    with pytest.raises(CameraFileError, match="prev= needs the INS records of this frame and the previous one"):
        bevgs.reconstruct(f["image"], calib=f["calib"], ins=f["cur"], prev=f["prev"])
    with pytest.raises(CameraFileError, match="give its image with prev="):
        bevgs.reconstruct(f["image"], calib=f["calib"], ins=f["cur"], prev_ins=f["prev_record"])


@pytest.mark.slow
def test_reconstruct_with_the_previous_frame_weighs_its_plane(synth_root, tmp_path, capsys):
    from PIL import Image

    from bevgs.cli import main

    f = _pair(synth_root)
    common = [str(f["image"]), "--calib", str(f["calib"]), "--index", str(f["index"]), "--video-frames", "2"]
    assert main(["reconstruct", *common, "--out", str(tmp_path / "mono")]) == 0
    assert main(["reconstruct", *common, "--prev", str(f["prev"]), "--sources", "prev",
                 "--out", str(tmp_path / "prev")]) == 0
    assert "plane of the views (prev): measured on prev from" in capsys.readouterr().out
    plane = json.loads((tmp_path / "prev" / "summary.json").read_text())["stereo_plane"]
    assert plane["sources"] == ["prev"] and plane["measured"] and plane["frame"]["sources_used"] == ["prev"]
    assert plane["frame"]["fallback"] == {} and plane["frame"]["pixels"] > 2000
    # the pose the sweep was given is the dataset's
    R, T = _dataset_pose(synth_root, f["cur"]["time"])
    np.testing.assert_allclose(plane["prev_pose"]["R"], R, atol=1e-6)
    np.testing.assert_allclose(plane["prev_pose"]["T_m"], T, atol=1e-5)
    # the model's shape on the weighted plane
    (mono, prev), (mono_sd, prev_sd) = ([np.load(tmp_path / d / f"{n}.npy") for d in ("mono", "prev")]
                                        for n in ("elevation", "uncertainty"))
    seen = np.isfinite(mono)
    assert np.array_equal(seen, np.isfinite(prev))
    shape = [np.where(seen, e - plane_values(_fit(e, seen)), 0.0) for e in (mono, prev)]
    np.testing.assert_allclose(shape[1], shape[0], atol=2e-5)
    coef, cov = (v[0].numpy() for v in weigh_planes(*(torch.as_tensor(v, dtype=torch.float64)[None] for v in (
        plane["own_plane"]["coef"], plane["views_plane"]["coef"], plane["views_plane"]["cov"]))))
    np.testing.assert_allclose(_fit(mono, seen), plane["own_plane"]["coef"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(_fit(prev, seen), coef, atol=2e-5)
    np.testing.assert_allclose(prev_sd[seen], np.sqrt(mono_sd ** 2 + plane_sd(cov) ** 2)[seen], rtol=1e-5)
    assert np.abs((prev - mono)[seen]).max() > 1e-3
    # both views together: one alignment over the two
    assert main(["reconstruct", *common, "--right", str(f["right"]), "--prev", str(f["prev"]), "--sources",
                 "right,prev", "--out", str(tmp_path / "both")]) == 0
    both = json.loads((tmp_path / "both" / "summary.json").read_text())["stereo_plane"]
    assert both["frame"]["sources_used"] == ["right", "prev"] and both["frame"]["pixels"] > plane["frame"]["pixels"]
    assert both["views_plane"]["sd_cm"] < plane["views_plane"]["sd_cm"]
    assert np.load(tmp_path / "both" / "elevation.npy").shape == mono.shape
    # a previous frame of another size
    small = tmp_path / "small.jpg"
    Image.open(f["prev"]).resize((480, 270)).save(small)
    assert main(["reconstruct", *common, "--prev", str(small), "--prev-time", f["prev_record"]["time"], "--sources",
                 "prev", "--out", str(tmp_path / "z")]) != 0
    assert "the previous frame's image is 480x270 and this frame's 960x540" in capsys.readouterr().err


@pytest.mark.slow
def test_the_api_takes_the_previous_frame_as_the_command_line_does(synth_root, tmp_path):
    import bevgs
    from bevgs.cli import main

    f = _pair(synth_root)
    rec = bevgs.reconstruct(f["image"], calib=f["calib"], ins=f["cur"], right=f["right"], prev=f["prev"],
                            prev_ins=f["prev_record"])
    assert rec.meta["stereo_plane"]["frame"]["sources_used"] == ["right", "prev"]
    for argv in (["--index", str(f["index"])],
                 ["--ins", str(_json(tmp_path, "cur.json", f["cur"])),
                  "--prev-ins", str(_json(tmp_path, "prev.json", f["prev_record"]))]):
        out = tmp_path / argv[0].strip("-")
        assert main(["reconstruct", str(f["image"]), "--calib", str(f["calib"]), *argv, "--right", str(f["right"]),
                     "--prev", str(f["prev"]), "--sources", "right,prev", "--video-frames", "2",
                     "--out", str(out)]) == 0
        for name, values in (("elevation", rec.elevation), ("uncertainty", rec.uncertainty)):
            assert np.load(out / f"{name}.npy").tobytes() == values.tobytes()
        said = json.loads((out / "summary.json").read_text())["stereo_plane"]
        assert said == json.loads(json.dumps(rec.meta["stereo_plane"]))
