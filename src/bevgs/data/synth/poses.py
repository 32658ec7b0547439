"""Poses and suspension: the car's path along the road, the two pose models that place
the cameras on it frame by frame (``rest``: a car body resting on its footprint's plane,
moved by the suspension; ``free``: height and attitude drawn apart from the road), and
the sequences they make (``make_sequence``: road, look, poses and where the drive is)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ...frames import HALF_PI, cam2vert, decompose_xyz, rot_x, rot_y, rot_z
from .config import FRAME_DT, SynthConfig, calibration_for
from .features import populate, road_macro_geometry
from .looks import random_appearance, with_camera
from .scene import DETAIL_RES, RoadScene

#: The car's footprint (m, across x along), centred on the camera's ground point:
#: the body rests on the least-squares plane of the road over it, so features
#: shorter than the car average out and larger ones tilt it. Sampled every ~10 cm.
FOOTPRINT = (1.8, 3.0)
FOOTPRINT_SAMPLES = (19, 31)
#: Suspension motion of the body about its rest on the footprint plane, drawn
#: independently per frame (1 sigma): pitch and roll (deg), bounce along the body's
#: up axis (m). The INS measures the pitch and roll (they are in the record); the
#: bounce is what no record nor image shows, the floor of a single-image method.
SUSPENSION_SIGMAS = {"pitch_deg": 0.15, "roll_deg": 0.10, "bounce_m": 0.003}


@dataclass
class FramePose:
    """One frame's left camera in the road frame: its centre and attitude (``cam_from_road``),
    and what the pose model knows beyond the images (height offset, body, suspension)."""

    time: str
    centre: np.ndarray  # camera centre, road frame
    pitch: float
    roll: float
    yaw: float  # small heading wiggle (rad), the free angle c of M = Rx(a) Ry(b) Rz(c)
    #: m, the camera's height above the road it rests on minus the nominal height
    #: (``rest``: rig spread + suspension bounce; ``free``: above the base plane)
    height_offset: float = 0.0
    #: ``rest``: [3, 3] road frame -> car body (= LiDAR/INS) frame; the INS record is its attitude
    body_from_road: np.ndarray | None = None
    #: ``rest``: (pitch, roll) rad of the suspension's motion of the body about its rest on the
    #: footprint plane; the INS sees it in the body's attitude, one image hardly does
    suspension: tuple[float, float] = (0.0, 0.0)

    def cam_from_road(self) -> np.ndarray:
        return rot_x(self.pitch + HALF_PI) @ rot_y(self.roll) @ rot_z(self.yaw)

    def vert_from_road(self) -> np.ndarray:
        return cam2vert(self.pitch, self.roll) @ self.cam_from_road()


@dataclass
class Sequence:
    """One drive: its road, its frames' poses, and where the road frame lies on the Earth."""

    name: str
    date_index: int
    scene: RoadScene
    poses: list[FramePose]
    heading: float  # rad, rotation of the road frame about up into ENU
    lla_ref: tuple[float, float, float]  # lon, lat (deg), alt (m) of the road-frame origin
    speed: float


def _time_string(date: str, seconds: float) -> str:
    """A frame's RSRD time stamp: the date, then hhmmss.mmm ``seconds`` into that day."""
    ms = int(round(seconds * 1000))
    s, ms = divmod(ms, 1000)
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{date}{h:02d}{m:02d}{s:02d}.{ms:03d}"


def make_sequence(index: int, cfg: SynthConfig, frames: int | None = None) -> Sequence:
    """Deterministic sequence ``index`` of the dataset with seed ``cfg.seed``."""
    rng = np.random.default_rng([cfg.seed, index])
    gen = torch.Generator().manual_seed(int(rng.integers(2 ** 31)))
    n = frames or cfg.frames
    speed = rng.uniform(2.0, 11.0)
    date_index = index % len(cfg.dates)
    length = speed * FRAME_DT * (n - 1)
    lateral0, sway = rng.uniform(-0.3, 0.3), rng.uniform(0.0, 0.25)
    sway_len = rng.uniform(15, 40)
    path = DrivePath(lateral0, sway, sway_len)
    scene = _road(path, length, cfg, rng, gen)
    date = cfg.dates[date_index]
    if cfg.pose == "free":
        poses = _free_poses(scene, rng, cfg, path, speed, n, date)
    else:
        poses = rest_poses(scene, rng, cfg, calibration_for(date_index, cfg.seed, cfg), path, speed, n, date)
    name = f"{date[:4]}-{date[4:6]}-{date[6:]}-seq{index:04d}"
    lla = (121.2 + rng.uniform(-0.1, 0.1), 31.0 + rng.uniform(-0.1, 0.1), rng.uniform(5, 50))
    return Sequence(name, date_index, scene, poses, float(rng.uniform(0, 2 * np.pi)), lla, speed)


def _road(path: DrivePath, length: float, cfg: SynthConfig, rng, gen: torch.Generator) -> RoadScene:
    """The road a sequence drives ``length`` m along ``path``: its macro-geometry, look and
    features, from 1 m ahead of the first camera (``free``) or from under the car (``rest``)
    to 9.5 m ahead of the last one (beyond the GT's reach)."""
    x0, y0 = path.lateral0 - path.sway - 2.6, 1.0
    if cfg.pose == "free":
        base = (rng.uniform(-0.02, 0.02), rng.uniform(-0.01, 0.01), rng.uniform(-2e-4, 2e-4))
        y_start, rows = y0, int((length + 8.5) / DETAIL_RES)
    else:
        base = road_macro_geometry(rng)
        y_start = -FOOTPRINT[1]  # the road under the car from the first frame on
        rows = int((y0 + length + 8.5 - y_start) / DETAIL_RES)
    scene = RoadScene(x0, y_start, int((2 * path.sway + 5.2) / DETAIL_RES), rows, base,
                      with_camera(random_appearance(rng, cfg.appearance), cfg.camera), gen, cfg.texture_filter)
    populate(scene, rng, path.x, y_start, y0 + length + 8.5)
    scene.finalise()
    return scene


@dataclass(frozen=True)
class DrivePath:
    """The car's lateral position x(y) along the road: an offset plus a slow sway."""

    lateral0: float
    sway: float
    sway_len: float

    def x(self, y):
        return self.lateral0 + self.sway * np.sin(2 * np.pi * y / self.sway_len)

    def dx_dy(self, y):
        return 2 * np.pi * self.sway / self.sway_len * np.cos(2 * np.pi * y / self.sway_len)


def _free_poses(scene: RoadScene, rng, cfg: SynthConfig, path: DrivePath, speed: float, n: int,
                date: str) -> list[FramePose]:
    """The ``free`` pose model: height and attitude drawn independently of the road."""
    h_cam = cfg.camera_height + rng.uniform(-cfg.height_jitter, cfg.height_jitter)
    p_lo, p_hi = np.deg2rad(cfg.pitch_range[0]), np.deg2rad(cfg.pitch_range[1])
    margin = min(np.deg2rad(0.5), (p_hi - p_lo) / 4)
    pitch0, roll0 = rng.uniform(p_lo + margin, p_hi - margin), np.deg2rad(rng.uniform(-1.6, 1.6))
    start = rng.uniform(0, 3600 * 8)
    poses = []
    for k in range(n):
        y = k * speed * FRAME_DT + rng.normal(0, 0.01)
        x = path.x(y)
        base = float(scene.base_height(torch.tensor(x), torch.tensor(y)))
        z = base + h_cam + rng.normal(0, 0.003)
        pitch = float(np.clip(pitch0 + rng.normal(0, np.deg2rad(0.35)), p_lo, p_hi))
        roll = float(np.clip(roll0 + rng.normal(0, np.deg2rad(0.25)), np.deg2rad(-2), np.deg2rad(2)))
        yaw = float(-np.arctan(path.dx_dy(y)))
        poses.append(FramePose(_time_string(date, start + k * FRAME_DT), np.array([x, y, z]), pitch, roll, yaw,
                               height_offset=z - base - cfg.camera_height))
    return poses


def footprint_plane(scene: RoadScene, x: float, y: float, heading: float):
    """The road plane the car rests on: the least-squares plane of the true surface
    over the footprint (``FOOTPRINT``) centred on the ground point (x, y), aligned
    with ``heading`` (rad from the road's +Y towards +X).

    Returns (ground [3]: the plane's point at (x, y); road_from_plane [3, 3]: columns
    right, forward (the heading in the plane) and up (the plane's normal))."""
    (w, l), (nw, nl) = FOOTPRINT, FOOTPRINT_SAMPLES
    T, S = np.meshgrid(np.linspace(-l / 2, l / 2, nl), np.linspace(-w / 2, w / 2, nw), indexing="ij")
    fwd = np.array([np.sin(heading), np.cos(heading), 0.0])
    right = np.array([np.cos(heading), -np.sin(heading), 0.0])
    dX, dY = S * right[0] + T * fwd[0], S * right[1] + T * fwd[1]
    Z, _, _ = scene.surface(torch.as_tensor(x + dX, dtype=torch.float32), torch.as_tensor(y + dY, dtype=torch.float32))
    A = np.stack([np.ones(dX.size), dX.ravel(), dY.ravel()], axis=1)
    (z0, gx, gy), *_ = np.linalg.lstsq(A, Z.double().numpy().ravel(), rcond=None)
    up = np.array([-gx, -gy, 1.0]) / np.sqrt(1.0 + gx * gx + gy * gy)
    forward = fwd - (fwd @ up) * up
    forward /= np.linalg.norm(forward)
    return np.array([x, y, z0]), np.stack([np.cross(forward, up), forward, up], axis=1)


def rest_poses(scene: RoadScene, rng, cfg: SynthConfig, calib: dict, path: DrivePath, speed: float, n: int,
               date: str) -> list[FramePose]:
    """The ``rest`` pose model: each frame the car body rests on its footprint plane,
    moved by the suspension (``SUSPENSION_SIGMAS``, unless ``cfg.suspension`` is off);
    the camera is mounted on it by the calibration's R, ``cfg.camera_height`` (+- the
    rig spread ``height_jitter``) above the plane along the body's up axis."""
    h_rig = cfg.camera_height + (rng.uniform(-cfg.height_jitter, cfg.height_jitter) if cfg.height_jitter > 0 else 0.0)
    start = rng.uniform(0, 3600 * 8)
    sig = SUSPENSION_SIGMAS
    poses = []
    for k in range(n):
        y = k * speed * FRAME_DT + rng.normal(0, 0.01)
        x = path.x(y)
        d_pitch, d_roll = np.deg2rad(rng.normal(0, sig["pitch_deg"])), np.deg2rad(rng.normal(0, sig["roll_deg"]))
        bounce = rng.normal(0, sig["bounce_m"])
        if not cfg.suspension:
            d_pitch = d_roll = bounce = 0.0
        ground, road_from_plane = footprint_plane(scene, x, y, float(np.arctan(path.dx_dy(y))))
        road_from_body = road_from_plane @ rot_x(d_pitch) @ rot_y(d_roll)
        centre = ground + (h_rig + bounce) * road_from_body[:, 2]
        a, roll, yaw = decompose_xyz(np.asarray(calib["R"]) @ road_from_body.T)  # cam_from_road
        poses.append(FramePose(_time_string(date, start + k * FRAME_DT), centre, a - HALF_PI, roll, yaw,
                               height_offset=h_rig + bounce - cfg.camera_height, body_from_road=road_from_body.T,
                               suspension=(float(d_pitch), float(d_roll))))
    return poses


def camera_height_offsets(cfg: SynthConfig) -> dict[str, float]:
    """{frame time: how far (cm) the camera is above its nominal height over the road}
    for every frame of the dataset ``cfg`` describes (the generator's own numbers).

    One image does not show this offset (the road's texture scale is random), yet
    it enters every cell of the frame's GT elevation (as minus itself): it bounds
    how well any single-image method can do on the data (``studies/geometry_floor.py``).
    ``free``: the camera's height above the road's base plane minus the nominal;
    ``rest``: the rig spread plus the suspension bounce."""
    return {t: h for t, (h, _, _) in suspension_motion(cfg).items()}


def suspension_motion(cfg: SynthConfig) -> dict[str, tuple[float, float, float]]:
    """{frame time: (height offset cm, suspension pitch rad, suspension roll rad)} for every
    frame of the dataset ``cfg`` describes (the generator's own numbers; the angles are zero
    for ``free``). The car plane assumes the road parallel to the body: the suspension's
    pitch and roll tilt it by that much about the ground point under the camera."""
    out = {}
    for i in range(cfg.sequences):
        for p in make_sequence(i, cfg).poses:
            out[p.time] = (100.0 * p.height_offset, *p.suspension)
    return out
