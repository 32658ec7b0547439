"""The RSRD-layout reader: round trip on generated data and every bad input."""

import os
import pickle
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from bevgs.config import DataConfig
from bevgs.data import DatasetError, RSRDDataset
from bevgs.data.pcd import read_pcd, write_pcd
from bevgs.fileio import UnsafePickleError, atomic_save_pickle, safe_pickle_load


@pytest.fixture
def root(synth_root, tmp_path):
    """A private, writable copy of the synthetic dataset (without point clouds)."""
    dst = tmp_path / "ds"
    shutil.copytree(synth_root, dst, ignore=shutil.ignore_patterns("*.pcd"))
    return dst


def test_round_trip_of_generated_data(synth_root, synth_cfg):
    train, test = RSRDDataset(synth_root, "train"), RSRDDataset(synth_root, "test")
    assert len(train) + len(test) == synth_cfg.sequences * synth_cfg.frames
    assert len(test) == synth_cfg.chunk  # one test chunk
    s = train[0]
    assert s["image"].shape == (3, 528, 960) and s["image"].dtype == torch.float32
    assert 0.0 <= s["image"].min() and s["image"].max() <= 1.0
    assert s["right_image"].shape == (3, 528, 960)
    assert s["ele_gt"].shape == (164, 64) and s["ele_gt"].dtype == torch.float32
    assert s["ele_mask"].dtype == torch.bool and s["valid"].dtype == torch.bool
    assert 0.118 < float(s["baseline"]) < 0.12
    gt, mask = pickle.loads((synth_root / "preprocessed" / "train" / f"{s['time']}.pkl").read_bytes())
    assert np.array_equal(s["ele_gt"].numpy(), gt) and np.array_equal(s["ele_mask"].numpy(), mask)
    # the default collate batches samples
    batch = torch.utils.data.default_collate([train[0], train[1]])
    assert batch["image"].shape == (2, 3, 528, 960) and len(batch["time"]) == 2


def test_downscaled_images_come_with_matching_K(synth_root):
    full = RSRDDataset(synth_root, "train")[0]
    half = RSRDDataset(synth_root, "train", DataConfig(image_scale=0.5))[0]
    assert half["image"].shape == (3, 264, 480)
    assert torch.allclose(half["K"][0, 0], full["K"][0, 0] / 2)
    assert torch.allclose(half["K"][0, 2], (full["K"][0, 2] + 0.5) / 2 - 0.5)


def test_next_frame_and_its_pose(synth_root):
    ds = RSRDDataset(synth_root, "train", DataConfig(with_next=True))
    s = ds[0]
    assert bool(s["has_next"]) and s["next_image"].shape == s["image"].shape
    assert abs(float(s["next_T"][2])) > 0.3  # the car drove forward (z of the camera)
    assert float(s["next_T"][2]) < 0  # a point ahead is closer in the next frame
    last = ds[ds.frames.index(next(f for f in ds.frames if f.next_record is None))]
    assert not bool(last["has_next"])


def _first_time(root):
    return sorted((root / "preprocessed" / "train").glob("*.pkl"))[0].stem


def _image_of(root, time, side="left"):
    return next((root / "train").glob(f"*/{side}_half/{time}.jpg"))


def test_missing_calibration(root):
    path = next((root / "calib").glob("*.pkl"))
    path.unlink()
    with pytest.raises(DatasetError, match=r"calib_\d{8}_half.pkl: no calibration for date"):
        RSRDDataset(root, "train")


def test_calibration_missing_a_key(root):
    path = next((root / "calib").glob("*.pkl"))
    d = safe_pickle_load(path)
    del d["B"]
    atomic_save_pickle(path, d)
    with pytest.raises(DatasetError, match=r"missing key\(s\) \['B'\]"):
        RSRDDataset(root, "train")[0]


def test_missing_image(root):
    t = _first_time(root)
    _image_of(root, t).unlink()
    ds = RSRDDataset(root, "train")
    i = [f.record["time"] for f in ds.frames].index(t)
    with pytest.raises(DatasetError, match=f"{t}.jpg: image not found"):
        ds[i]


def test_unreadable_image(root):
    t = _first_time(root)
    _image_of(root, t, "right").write_bytes(b"not a jpeg")
    ds = RSRDDataset(root, "train")
    i = [f.record["time"] for f in ds.frames].index(t)
    with pytest.raises(DatasetError, match="unreadable image"):
        ds[i]


def test_wrong_image_size(root):
    t = _first_time(root)
    p = _image_of(root, t)
    Image.open(p).resize((640, 360)).save(p)
    ds = RSRDDataset(root, "train")
    i = [f.record["time"] for f in ds.frames].index(t)
    with pytest.raises(DatasetError, match="image is 640x360, expected 960x540"):
        ds[i]


@pytest.mark.parametrize("bad, message", [
    ([np.zeros((160, 64), np.float32), np.ones((160, 64), bool)], r"expected \(164, 64\)"),
    ([np.zeros((164, 64), np.int32), np.ones((164, 64), bool)], "ele_gt has dtype int32"),
    ([np.zeros((164, 64), np.float32), np.ones((164, 64), np.uint8)], "ele_mask has dtype uint8"),
    ({"ele_gt": 0}, r"must be \[ele_gt, ele_mask\]"),
])
def test_bad_ground_truth(root, bad, message):
    t = _first_time(root)
    atomic_save_pickle(root / "preprocessed" / "train" / f"{t}.pkl", bad)
    ds = RSRDDataset(root, "train")
    i = [f.record["time"] for f in ds.frames].index(t)
    with pytest.raises(DatasetError, match=message):
        ds[i]


def test_missing_ground_truth_fails_or_is_skipped_and_counted(root):
    t = _first_time(root)
    (root / "preprocessed" / "train" / f"{t}.pkl").unlink()
    with pytest.raises(DatasetError, match=f"{t}.pkl: ground-truth file not found"):
        RSRDDataset(root, "train")
    n_all = len(RSRDDataset(root, "test"))
    ds = RSRDDataset(root, "train", DataConfig(skip_bad=True))
    assert len(ds.skipped) == 1 and t in ds.skipped.reasons[0]
    assert t not in [f.record["time"] for f in ds.frames] and n_all > 0


@pytest.mark.parametrize("edit, message", [
    (lambda r: r.pop("pitch"), "record 0 is missing key 'pitch'"),
    (lambda r: r.update(yaw="north"), "record 0 key 'yaw' is str"),
    (lambda r: r.update(time="yesterday"), "does not start with a YYYYMMDD date"),
    (lambda r: r.update(path="nosequence"), "is not of the form 'dense/<sequence>'"),
])
def test_malformed_index_records(root, edit, message):
    path = sorted((root / "filenames" / "train").glob("*.pkl"))[0]
    records = safe_pickle_load(path)
    edit(records[0])
    atomic_save_pickle(path, records)
    with pytest.raises(DatasetError, match=message):
        RSRDDataset(root, "train")


def test_index_that_is_not_a_list(root):
    path = sorted((root / "filenames" / "train").glob("*.pkl"))[0]
    atomic_save_pickle(path, {"time": "x"})
    with pytest.raises(DatasetError, match="index must be a list of frame records"):
        RSRDDataset(root, "train")


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_pickle_asking_for_code_is_refused(root):
    path = sorted((root / "filenames" / "train").glob("*.pkl"))[0]
    path.write_bytes(pickle.dumps([_Evil()]))
    with pytest.raises(UnsafePickleError, match=r"refusing to load '(posix|os|nt)\.system'"):
        RSRDDataset(root, "train")


def test_truncated_pickle(tmp_path):
    p = tmp_path / "x.pkl"
    p.write_bytes(pickle.dumps([1, 2, 3])[:-3])
    with pytest.raises(ValueError, match="not a readable pickle"):
        safe_pickle_load(p)


def test_unknown_split_and_missing_index(tmp_path):
    with pytest.raises(DatasetError, match="unknown split"):
        RSRDDataset(tmp_path, "val")
    with pytest.raises(DatasetError, match="index directory for split 'train' not found"):
        RSRDDataset(tmp_path, "train")


def test_pcd_ascii_and_binary_agree(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 3))
    write_pcd(tmp_path / "a.pcd", pts, binary=False)
    write_pcd(tmp_path / "b.pcd", pts, binary=True)
    a, b = read_pcd(tmp_path / "a.pcd"), read_pcd(tmp_path / "b.pcd")
    np.testing.assert_allclose(a, pts, atol=1e-6)
    np.testing.assert_allclose(b, pts.astype(np.float32), atol=0)
    (tmp_path / "c.pcd").write_bytes((tmp_path / "b.pcd").read_bytes()[:-10])
    with pytest.raises(ValueError, match="binary PCD truncated"):
        read_pcd(tmp_path / "c.pcd")


def test_preprocess_counts_do_not_overflow():
    from bevgs.data.preprocess import bin_elevation

    pts = np.tile(np.array([[0.0, 1.05, 4.0]]), (1000, 1))  # 1000 points in one cell
    ele, mask, counts = bin_elevation(pts)
    assert counts.max() == 1000 and mask.sum() == 1
    assert ele[mask][0] == pytest.approx(5.0, abs=1e-4)


def test_photometric_augmentation_is_shared_by_the_images_of_a_sample():
    from bevgs.data.augment import photometric_augment

    img = torch.rand(3, 24, 32)
    s = photometric_augment({"image": img.clone(), "right_image": img.clone()}, torch.Generator().manual_seed(1))
    assert (s["image"] - img).abs().mean() > 0.02  # changed
    assert (s["image"] - s["right_image"]).abs().mean() < 0.03  # the same jitter (noise aside)
    assert s["image"].min() >= 0 and s["image"].max() <= 1


def test_calibration_for_another_image_size_is_refused(root):
    for path in (root / "calib").glob("*.pkl"):
        d = safe_pickle_load(path)
        d["Width"], d["Height"] = 1920, 1080
        atomic_save_pickle(path, d)
    with pytest.raises(DatasetError, match="calibration is for 1920x1080 images"):
        RSRDDataset(root, "train")
