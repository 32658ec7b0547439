"""The synthetic generator against the camera model and the pose formulas."""

import numpy as np
import pytest

from bevgs import frames as F
from bevgs.config import RSRD_IMAGE_HEIGHT, RSRD_IMAGE_WIDTH
from bevgs.data import RSRDDataset
from bevgs.data.preprocess import preprocess_dataset
from bevgs.data.rsrd import load_gt
from bevgs.data.synth import SynthConfig, calibration_for, ins_record, make_sequence
from bevgs.data.synth.raycast import render
from bevgs.data.synth.truth import surface_in_vertical

MARKER = (1.0, 0.0, 0.0)  # pure red: nothing else in the scene is


def _marker_centroid(image: np.ndarray):
    r, g, b = (image[..., c].astype(float) for c in range(3))
    m = (r - np.maximum(g, b)) / 255.0
    m = np.clip(m - 0.15, 0, None)
    assert m.sum() > 5, "marker not visible"
    v, u = np.nonzero(m)
    w = m[v, u]
    return np.array([(u * w).sum() / w.sum(), (v * w).sum() / w.sum()])


@pytest.fixture(scope="module")
def marked_sequence():
    cfg = SynthConfig(seed=11)
    seq = make_sequence(0, cfg, frames=2)
    seq.scene.look.noise_std = 0.0
    seq.scene.look.blur_sigma = 0.0
    calib = calibration_for(seq.date_index, cfg.seed, cfg)
    return seq, calib


@pytest.mark.slow
@pytest.mark.parametrize("cell", [(100, 20), (30, 50), (150, 5)])
def test_marker_at_a_cell_appears_where_the_camera_model_projects_it(marked_sequence, cell):
    seq, calib = marked_sequence
    pose = seq.poses[0]
    g = F.GEOMETRY_GRID
    x, z = g.x_centres()[cell[1]], g.z_centres()[cell[0]]
    y = float(surface_in_vertical(seq.scene, pose, np.array([x]), np.array([z]))[0])
    p_vert = np.array([x, y, z])
    P = pose.centre + pose.vert_from_road().T @ p_vert  # road frame
    seq.scene.look.markers = [(P[0], P[1], 0.008 * z, MARKER)]  # ~8 px wide at any distance
    # the camera as the loader sees it: through the written INS record and the pose formula
    rec = ins_record(seq, pose, calib)
    _, _, R_vert2cam, _ = F.ins_pose(rec, calib["R"])
    cam = F.StereoCamera(calib["K"], R_vert2cam, calib["B"] / 1000, RSRD_IMAGE_WIDTH, RSRD_IMAGE_HEIGHT)
    R = pose.cam_from_road()
    B = calib["B"] / 1000
    for right in (False, True):
        centre = pose.centre + (R.T @ np.array([B, 0, 0]) if right else 0)
        img = render(seq.scene, calib["K"], R, centre, RSRD_IMAGE_WIDTH, RSRD_IMAGE_HEIGHT)
        uv, _ = cam.project_vertical(p_vert[None], right=right)
        assert np.linalg.norm(_marker_centroid(img) - uv[0]) < 1.0


def test_next_frame_pose_maps_a_road_point_to_where_the_next_image_shows_it(marked_sequence):
    seq, calib = marked_sequence
    p0, p1 = seq.poses
    x, z = 0.1, 2.6 + seq.speed * 0.2  # ahead of the next frame's near edge
    y = float(surface_in_vertical(seq.scene, p0, np.array([x]), np.array([z]))[0])
    p_vert = np.array([x, y, z])
    P = p0.centre + p0.vert_from_road().T @ p_vert
    seq.scene.look.markers = [(P[0], P[1], 0.02, MARKER)]
    rec0, rec1 = ins_record(seq, p0, calib), ins_record(seq, p1, calib)
    _, _, R_vert2cam, _ = F.ins_pose(rec0, calib["R"])
    R_rel, T_rel = F.frame_relative_pose(rec0, rec1, calib["R"], calib["T"])
    p_next = R_rel @ (R_vert2cam @ p_vert) + T_rel
    uv, _ = F.project(calib["K"], p_next[None])
    img = render(seq.scene, calib["K"], p1.cam_from_road(), p1.centre, RSRD_IMAGE_WIDTH, RSRD_IMAGE_HEIGHT)
    assert np.linalg.norm(_marker_centroid(img) - uv[0]) < 1.0
    # and the marker really moved: the current frame shows it elsewhere
    uv_cur, _ = F.project(calib["K"], (R_vert2cam @ p_vert)[None])
    assert np.linalg.norm(uv_cur - uv) > 20


@pytest.mark.slow
def test_loader_recovers_generated_pitch_and_roll(synth_root, synth_cfg):
    for split in ("train", "test"):
        ds = RSRDDataset(synth_root, split)
        truth = {}
        for s in range(synth_cfg.sequences):
            for pose in make_sequence(s, synth_cfg).poses:
                truth[pose.time] = pose
        for i in range(len(ds)):
            sample = ds[i]
            pose = truth[sample["time"]]
            cam = ds.camera(i)
            p, r, _, _ = F.ins_pose(ds.frames[i].record, ds.calibration(sample["time"]).R)
            assert abs(p - pose.pitch) < 1e-4 and abs(r - pose.roll) < 1e-4
            assert np.allclose(cam.R_vert2cam, F.vert2cam(pose.pitch, pose.roll), atol=1e-4)


def test_generated_roads_have_range_texture_and_valid_cells(synth_root):
    ds = RSRDDataset(synth_root, "train")
    spans = []
    for i in range(len(ds)):
        s = ds[i]
        valid = s["valid"]
        assert 0.3 < valid.float().mean() < 0.95  # LiDAR-like gaps, but mostly observed
        assert valid[-20:].float().mean() > valid[:20].float().mean()  # near rows denser than far
        e = s["ele_gt"][valid]
        assert e.abs().max() < 20
        spans.append(float(e.max() - e.min()))
        assert s["image"].std() > 0.01
    assert max(spans) > 2.0  # real relief, not a flat plane


@pytest.mark.slow
def test_preprocess_reproduces_generated_gt(synth_root, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(synth_root, root)
    before = {p.name: load_gt(p) for p in (root / "preprocessed").rglob("*.pkl")}
    shutil.rmtree(root / "preprocessed")
    stats = preprocess_dataset(root)
    assert stats["written"] == len(before) and stats["missing_pcd"] == 0
    for p in (root / "preprocessed").rglob("*.pkl"):
        gt, mask = load_gt(p)
        gt0, mask0 = before[p.name]
        assert (mask == mask0).all()
        np.testing.assert_allclose(gt[mask], gt0[mask], atol=2e-3)


@pytest.mark.slow
def test_synth_is_deterministic_and_resumes(tmp_path):
    from bevgs.data.synth import write_dataset

    cfg = SynthConfig(sequences=1, frames=2, chunk=2, seed=5, pcd=False)
    a = write_dataset(tmp_path / "a", cfg)
    assert a["rendered"] == 2
    again = write_dataset(tmp_path / "a", cfg)
    assert again["rendered"] == 0  # finished sequences are kept
    write_dataset(tmp_path / "b", cfg)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


@pytest.mark.slow
def test_parallel_workers_write_the_same_bytes(tmp_path):
    from bevgs.data.synth import write_dataset

    cfg = SynthConfig(sequences=2, frames=1, chunk=1, seed=5, pcd=False)
    seen = []
    one = write_dataset(tmp_path / "one", cfg)
    two = write_dataset(tmp_path / "two", cfg, progress=lambda d, t, s: seen.append((d, t)), workers=2)
    assert one["rendered"] == two["rendered"] == 2 and seen[-1] == (2, 2)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert len(files) > 5
    for rel in files:
        assert (tmp_path / "one" / rel).read_bytes() == (tmp_path / "two" / rel).read_bytes(), rel


@pytest.mark.slow
def test_resume_with_other_settings_is_refused(tmp_path):
    from bevgs.data.synth import write_dataset

    write_dataset(tmp_path / "a", SynthConfig(sequences=1, frames=1, chunk=1, seed=5, pcd=False))
    with pytest.raises(ValueError, match=r"other settings \(seed: 5 there, 6 now\)"):
        write_dataset(tmp_path / "a", SynthConfig(sequences=1, frames=1, chunk=1, seed=6, pcd=False))


def test_wide_appearance_reaches_beyond_the_rsrd_look():
    from bevgs.data.synth.looks import APPEARANCE_RANGES, random_appearance

    rsrd, wide = APPEARANCE_RANGES["rsrd"], APPEARANCE_RANGES["wide"]
    gains = {"rsrd": [], "wide": []}
    for look in gains:
        for seed in range(200):
            a = random_appearance(np.random.default_rng(seed), look)
            gains[look].append(a.gain)
            assert APPEARANCE_RANGES[look]["noise"][0] <= a.noise_std <= APPEARANCE_RANGES[look]["noise"][1]
    g_r, g_w = np.array(gains["rsrd"]), np.array(gains["wide"])
    assert g_r.min() >= rsrd["gain"][0] and g_r.max() <= rsrd["gain"][1]
    assert g_w.min() < rsrd["gain"][0] and g_w.max() > rsrd["gain"][1]  # reaches beyond the RSRD look
    assert wide["gain"][0] <= g_w.min() and g_w.max() <= wide["gain"][1]
    with pytest.raises(ValueError, match="unknown appearance"):
        random_appearance(np.random.default_rng(0), "cartoon")


def test_camera_height_offsets_cover_every_frame_within_the_jitter(synth_root, synth_cfg):
    from bevgs.data.synth import camera_height_offsets, make_sequence

    offsets = camera_height_offsets(synth_cfg)
    times = {str(f.record["time"]) for split in ("train", "test") for f in RSRDDataset(synth_root, split).frames}
    assert times == set(offsets)
    jitter_cm = 100 * synth_cfg.height_jitter
    for i in range(synth_cfg.sequences):
        per_seq = np.array([offsets[p.time] for p in make_sequence(i, synth_cfg).poses])
        assert np.all(np.abs(per_seq) <= jitter_cm + 1.5)  # +- jitter per sequence, 3 mm bounce per frame
        assert per_seq.std() < 0.6  # one ride height per sequence
