"""Synthetic roads written in the exact RSRD layout, with exact ground truth.

Each sequence is a straight stretch of road driven at 2-11 m/s and recorded at
5 Hz by an RSRD-like stereo rig (``rig.RSRD_RIG``'s frame and baseline, 0.1188 m;
fx ~ 1000, cx ~ 498, cy ~ 260). Two pose models place the cameras (``SynthConfig.pose``):

* ``rest`` (the default): the rig is bolted to a car whose wheels rest on the
  road, as RSRD was recorded. Each date's calibration fixes the camera's mount
  (pitched 16-22 deg down relative to the car body, spread over the dates). Each
  frame the body rests on the least-squares plane of the road under the car's
  footprint (``poses.FOOTPRINT``, so a speed hump or pothole under the car pitches it),
  plus suspension pitch, roll and bounce (``poses.SUSPENSION_SIGMAS``); the camera is
  the nominal height above that plane along the body's up axis, and the INS
  record is the body attitude. The road has a grade, a cross-fall and vertical
  curvature (``features.ROAD_MACRO_GEOMETRY``), so a graded road shows a ramp in the
  gravity-aligned GT, as it does in RSRD.
* ``free``: the earlier model: camera 1.1 m +- ``height_jitter`` above the road
  (per sequence), pitched within ``pitch_range`` and rolled within +-2 deg
  independently of the road, with per-frame pitch/roll vibration. Kept so that
  the datasets made with it reproduce byte for byte.

INS records are written so that the RSRD pose formula (``frames.ins_pose``)
recovers each frame's exact camera pitch and roll, then (``SynthConfig.ins_noise``,
on by default) the errors of an RTK-grade INS are added to the records' lon, lat,
alt, yaw, pitch and roll (``truth.INS_NOISE_SIGMAS``): each channel drifts as a
first-order Gauss-Markov process with time constant ``truth.INS_NOISE_TAU_S``, so the
error between consecutive frames is a fraction of the absolute one. The errors
come from their own random stream: the images are the truth and do not change with
the noise setting. GT is the mean of the true surface over each 3 cm cell of the
vertical frame the frame's written record gives (``truth.recorded_attitude``: as
RSRD's GT, binned in each frame's R_cam2vert from its record, so a record's
attitude error tilts the GT's frame as it tilts every reader's), sampled 4 x 4 per
cell; the point cloud holds exactly those samples of the valid cells (plus
clutter outside the ROI), so ``preprocess`` rebuilds the GT. Everything is
deterministic from the seed; sequences already written are kept when a run is
resumed.

The package holds the whole generator:

* ``config``: the settings (``SynthConfig``), dates, INS noise levels and each date's calibration;
* ``features``: the road's macro-geometry and its damage and furniture;
* ``looks``: every appearance look (``rsrd``, ``wide``, ``broad``);
* ``poses``: the car's path, the ``rest`` and ``free`` pose models, suspension, the sequences;
* ``truth``: GT, the LiDAR point cloud and the INS records with their errors;
* ``writer``: the settings manifest and the dataset's files;
* ``scene`` and ``raycast``: the procedural road and its renderer (ray casting, shading,
  camera response), independent of bevgs' Gaussian rasteriser.

Readers of a dataset take its nominal camera height from ``data.manifest``, not from here.

May import: bevgs.frames, bevgs.rig, bevgs.fileio, bevgs.data.manifest, bevgs.data.pcd, bevgs.data.rsrd, bevgs.validate
"""

from .config import DATES, FRAME_DT, INS_NOISE_LEVELS, POSE_MODELS, SynthConfig, calibration_for, parse_ins_noise
from .looks import random_appearance
from .poses import FramePose, Sequence, camera_height_offsets, make_sequence, suspension_motion
from .truth import ins_errors, ins_record, sequence_records
from .writer import config_from_manifest, manifest_settings, write_dataset

__all__ = ["DATES", "FRAME_DT", "INS_NOISE_LEVELS", "POSE_MODELS", "FramePose", "Sequence", "SynthConfig",
           "calibration_for", "camera_height_offsets", "config_from_manifest", "ins_errors", "ins_record",
           "make_sequence", "manifest_settings", "parse_ins_noise", "random_appearance", "sequence_records",
           "suspension_motion", "write_dataset"]
