"""The truth a frame is written with: the GT elevation (the mean of the true surface over
each cell of the frame's vertical frame, the one its INS record gives), the LiDAR-like point
cloud it is built from, and the INS record of the frame, exact or with the errors of an
RTK-grade unit."""

from __future__ import annotations

import numpy as np
import torch

from ...frames import (GEOMETRY_GRID, REF_PLANE_Y, RSRD_DEG2RAD, cam2vert, enu_to_lla, ins_angles,
                       ins_angles_for_camera, ins_pose, rot_z, y_to_elevation)
from .config import FRAME_DT, SynthConfig, calibration_for
from .poses import FramePose, Sequence
from .scene import RoadScene

GT_SUBSAMPLES = 4  # per cell and axis
#: The errors of an RTK-grade INS/GNSS solution (1 sigma), per channel of the written
#: records: position in ENU metres (converted to lon, lat, alt), attitude in the record's
#: degrees. ``SynthConfig.ins_noise`` scales them all (1: this grade; 0: exact records).
INS_NOISE_SIGMAS = {"east_m": 0.01, "north_m": 0.01, "up_m": 0.02, "yaw_deg": 0.1, "pitch_deg": 0.03, "roll_deg": 0.03}
INS_NOISE_CHANNELS = tuple(INS_NOISE_SIGMAS)
#: s, the correlation time of the errors: each channel is a first-order Gauss-Markov process,
#: e_k = phi e_(k-1) + sqrt(1 - phi^2) sigma w_k, phi = exp(-dt / tau), e_0 ~ N(0, sigma^2)
INS_NOISE_TAU_S = 10.0
#: The errors of sequence s are drawn from ``numpy.random.default_rng([seed, s, INS_NOISE_STREAM])``,
#: a stream no other draw uses (1 is the GT's and point clouds')
INS_NOISE_STREAM = 2


def vertical_from_road(pose: FramePose, attitude=None) -> np.ndarray:
    """[3, 3] road frame -> the frame's vertical frame: the camera's own (``pose``) or, with
    ``attitude`` (pitch, roll rad), the one a record with that camera attitude gives."""
    return pose.vert_from_road() if attitude is None else cam2vert(*attitude) @ pose.cam_from_road()


def recorded_attitude(record: dict, calib: dict, exact: bool):
    """The camera (pitch, roll) that RSRD's pose formula reads from ``record`` (``frames.ins_pose``),
    or None where the record is ``exact`` (it recovers the pose's own). The GT and the point
    cloud live in this vertical frame: RSRD's GT is binned from the point cloud in each
    frame's R_cam2vert from its INS record (docs/data.md), so the record's attitude
    error tilts the GT's frame as it tilts the frame every reader predicts in."""
    return None if exact else ins_pose(record, np.asarray(calib["R"]))[:2]


def surface_in_vertical(scene: RoadScene, pose: FramePose, x: np.ndarray, z: np.ndarray, iters: int = 4,
                        attitude=None):
    """Vertical-frame y of the surface under vertical-frame (x, z) points: intersect
    the vertical-frame y axis through each point with the height field (the vertical frame
    of ``vertical_from_road``)."""
    V = torch.as_tensor(vertical_from_road(pose, attitude), dtype=torch.float64)
    C = torch.as_tensor(pose.centre, dtype=torch.float64)
    xt = torch.as_tensor(x, dtype=torch.float64)
    zt = torch.as_tensor(z, dtype=torch.float64)
    y = torch.full_like(xt, REF_PLANE_Y)
    ax, ay, az = V[0], V[1], V[2]  # road-frame directions of the vertical axes (rows of V)
    for _ in range(iters):
        P = C + xt[..., None] * ax + y[..., None] * ay + zt[..., None] * az
        S, _, _ = scene.surface(P[..., 0].float(), P[..., 1].float())
        y = y - (P[..., 2] - S.double()) / ay[2]  # ay points down: dZ/dy = ay[2] < 0
    return y.numpy()


def lidar_mask(rng, shape=GEOMETRY_GRID.shape) -> np.ndarray:
    """A LiDAR-like validity mask: dense near, gappy far away and at the lateral edges."""
    nz, nx = shape
    dist = 1.0 - np.arange(nz)[:, None] / (nz - 1)  # 1 at the far edge (row 0), 0 near
    coarse = torch.as_tensor(rng.normal(size=(1, 1, nz // 8 + 2, nx // 8 + 2)))
    blobs = torch.nn.functional.interpolate(coarse, size=(nz, nx), mode="bicubic", align_corners=True)[0, 0].numpy()
    keep = blobs > (dist ** 2 * 2.2 - 1.2)
    edge = rng.uniform(0, 4, size=(nz, 1)) + 3 * dist * rng.uniform(0, 1, size=(nz, 1))
    cols = np.arange(nx)[None]
    keep &= (cols >= edge.astype(int)) & (cols < nx - (edge * rng.uniform(0.5, 1.5)).astype(int))
    return keep


def frame_ground_truth(scene: RoadScene, pose: FramePose, rng, attitude=None):
    """(ele_gt [164, 64] float32 cm, ele_mask [164, 64] bool, samples [N, 3] vertical frame).

    ``samples`` are the 4 x 4 surface points per valid cell whose mean is the GT, in the
    vertical frame of ``attitude`` (``recorded_attitude``; None: the camera's own)."""
    g = GEOMETRY_GRID
    s = GT_SUBSAMPLES
    offs = (np.arange(s) + 0.5) / s * g.cell
    xs = (g.x_min + np.arange(g.nx)[:, None] * g.cell + offs[None]).reshape(-1)  # [nx*s]
    zs = (g.z_max - np.arange(g.nz)[:, None] * g.cell - offs[None]).reshape(-1)  # [nz*s], far first
    Z, X = np.meshgrid(zs, xs, indexing="ij")
    Y = surface_in_vertical(scene, pose, X, Z, attitude=attitude)
    cell_mean = Y.reshape(g.nz, s, g.nx, s).mean(axis=(1, 3))
    elevation = y_to_elevation(cell_mean).astype(np.float32)
    mask = lidar_mask(rng) & (elevation > -20) & (elevation < 20)
    keep = np.repeat(np.repeat(mask, s, axis=0), s, axis=1)
    samples = np.stack([X[keep], Y[keep], Z[keep]], axis=1)
    return np.where(mask, elevation, 0.0).astype(np.float32), mask, samples


def clutter_points(rng, n: int = 4000) -> np.ndarray:
    """Vertical-frame points the GT recipe must discard: road outside the ROI and
    overhanging objects (y < 0.5) above it."""
    far = np.stack([rng.uniform(-4, 4, n), rng.uniform(1.08, 1.12, n), rng.uniform(7.2, 20, n)], 1)
    side = np.stack([rng.uniform(1.0, 4, n // 4), rng.uniform(1.05, 1.15, n // 4), rng.uniform(2, 7, n // 4)], 1)
    above = np.stack([rng.uniform(-1, 0.9, n // 8), rng.uniform(-0.5, 0.45, n // 8), rng.uniform(2.2, 7, n // 8)], 1)
    return np.concatenate([far, side, above])


def vertical_to_lidar(points_vert: np.ndarray, pose: FramePose, calib: dict, attitude=None) -> np.ndarray:
    """[N, 3] points of the frame's vertical frame (that of ``attitude``, as in
    ``frame_ground_truth``) in the LiDAR frame (``calib``'s R, T), as the frame's point cloud
    holds them."""
    p_cam = points_vert @ np.linalg.inv(cam2vert(*((pose.pitch, pose.roll) if attitude is None else attitude))).T
    return (p_cam - np.asarray(calib["T"])) @ np.asarray(calib["R"])  # R^T (p - T), row form


def ins_record(seq: Sequence, pose: FramePose, calib: dict, error=None) -> dict:
    """The RSRD index record of one frame (INS attitude in the LiDAR frame, LLA of the INS).

    ``error``: None, the exact record; else the INS errors of the frame, a mapping of
    ``INS_NOISE_CHANNELS`` (a row of ``ins_errors``): the position error (ENU metres) moves
    the point whose lon, lat and alt are written, the attitude errors (deg) add to the
    record's yaw, pitch and roll."""
    R_l2c = calib["R"]
    if pose.body_from_road is not None:  # rest: the INS measures the body's attitude
        yaw, pitch, roll = ins_angles(rot_z(seq.heading) @ pose.body_from_road.T)  # R_cur2enu
    else:
        yaw, pitch, roll = ins_angles_for_camera(pose.pitch, pose.roll, pose.yaw - seq.heading, R_l2c)
    enu_from_road = rot_z(seq.heading)
    lidar_road = pose.centre + pose.cam_from_road().T @ np.asarray(calib["T"])
    enu = enu_from_road @ lidar_road
    if error is not None:
        enu = enu + np.array([error["east_m"], error["north_m"], error["up_m"]], dtype=np.float64)
        yaw = float((yaw + error["yaw_deg"]) % (2 * np.pi / RSRD_DEG2RAD))  # the range ``ins_angles`` writes
        pitch, roll = float(pitch + error["pitch_deg"]), float(roll + error["roll_deg"])
    lon, lat, alt = enu_to_lla(enu, *seq.lla_ref)
    vel = enu_from_road @ np.array([0.0, seq.speed, 0.0])
    return {"time": pose.time, "lon": lon, "lat": lat, "alt": alt * 1000.0, "vel_e": float(vel[0] * 1000),
            "vel_n": float(vel[1] * 1000), "yaw": yaw, "roll": roll, "pitch": pitch,
            "path": f"dense/{seq.name}"}


def gauss_markov(rng, n: int, sigma, tau: float, dt: float) -> np.ndarray:
    """[n, len(sigma)] first-order Gauss-Markov series, one column per channel:
    e_0 ~ N(0, sigma^2), e_k = phi e_(k-1) + sqrt(1 - phi^2) sigma w_k, phi = exp(-dt / tau),
    so every e_k has standard deviation sigma and the lag-1 correlation is phi. The first
    m rows do not depend on n (a longer series extends a shorter one)."""
    sigma = np.asarray(sigma, dtype=np.float64)
    w = rng.standard_normal((n, sigma.size))
    phi = np.exp(-dt / tau)
    drive = np.sqrt(1.0 - phi * phi)
    e = np.empty((n, sigma.size))
    for k in range(n):
        e[k] = w[k] if k == 0 else phi * e[k - 1] + drive * w[k]
    return e * sigma


def ins_errors(cfg: SynthConfig, index: int, n: int | None = None) -> np.ndarray | None:
    """[n, 6] INS errors of the frames of sequence ``index`` (columns ``INS_NOISE_CHANNELS``:
    ENU metres, then yaw, pitch, roll in degrees; n: ``cfg.frames``), or None when
    ``cfg.ins_noise`` is 0. Drawn from the sequence's own stream (``INS_NOISE_STREAM``), so
    they change nothing else the generator draws; a scale factor scales the same draws."""
    if cfg.ins_noise == 0:
        return None
    rng = np.random.default_rng([cfg.seed, index, INS_NOISE_STREAM])
    sigma = [cfg.ins_noise * INS_NOISE_SIGMAS[c] for c in INS_NOISE_CHANNELS]
    return gauss_markov(rng, n or cfg.frames, sigma, INS_NOISE_TAU_S, FRAME_DT)


def ins_noise_model(cfg: SynthConfig) -> dict | None:
    """The INS error model of ``cfg`` as the manifest records it (None: exact records)."""
    if cfg.ins_noise == 0:
        return None
    return {"grade": "rtk" if cfg.ins_noise == 1 else f"rtk x {cfg.ins_noise:g}",
            "fields": ["lon", "lat", "alt", "yaw", "pitch", "roll"],
            "sigma": {c: cfg.ins_noise * v for c, v in INS_NOISE_SIGMAS.items()},
            "process": "first-order Gauss-Markov per channel: e_k = phi e_(k-1) + sqrt(1 - phi^2) sigma w_k, "
                       "phi = exp(-dt / tau), e_0 ~ N(0, sigma^2)",
            "tau_s": INS_NOISE_TAU_S, "dt_s": FRAME_DT,
            "stream": f"numpy.random.default_rng([seed, sequence, {INS_NOISE_STREAM}])"}


def sequence_records(seq: Sequence, index: int, cfg: SynthConfig, calib: dict | None = None,
                     noise: bool = True) -> list[dict]:
    """The index records of every frame of sequence ``index`` (``seq = make_sequence(index, cfg)``):
    as ``write_dataset`` writes them (``noise``), or exact (the generator's truth)."""
    calib = calib if calib is not None else calibration_for(seq.date_index, cfg.seed, cfg)
    errors = ins_errors(cfg, index, len(seq.poses)) if noise else None
    return [ins_record(seq, pose, calib, None if errors is None else dict(zip(INS_NOISE_CHANNELS, errors[k])))
            for k, pose in enumerate(seq.poses)]
