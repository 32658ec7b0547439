"""The road plane a car-plane model's prior is built from, in one place.

May import: bevgs.frames, bevgs.config, bevgs.data

* ``car``: the car plane, the road the calibration and the INS place under the car
  (``CarPlane``, ``car_plane_elevation``, ``car_plane_prior``), the mount turned by a tilt
  (``tilted_mount``) and the camera's view of vertical-frame points (``project_points``);
* ``lanes``: the road's tilt against it read from the lane markings of one image
  (``lane_pitch``, ``LanePitch``);
* ``track``: its offset and tilt read from the road under the drive's other frames
  (``track_plane``, ``TrackPlane``, ``elevation_sd``);
* ``mounts``, ``lane_samples``, ``track_samples``, ``samples``: a split with each frame's
  mount turned by one of them (``plane_samples``), for evaluation, calibration and training;
* ``fit``: the priors of ``bevgs.config.PlaneConfig`` refitted on a dataset's own frames
  (``bevgs calibrate``).

``PLANES`` is the one vocabulary: ``--plane`` on the command line (``bevgs.commands._args.
add_plane_argument``) and ``plane=`` of ``bevgs.reconstruct``. This module imports nothing
heavy, so that the command line and ``import bevgs`` read it without torch.
"""

#: The planes a model's car-plane prior can be built from: name -> what it is.
PLANES = {
    "car": "the car plane as calibrated: the mount and the frame's own INS attitude",
    "lanes": "the car plane turned by the road's tilt that two or more lane markings in the image show",
    "track": "the car plane moved (tilt and offset) by the road under the drive's other frames, "
             "before and after the frame",
    "track-past": "the car plane moved by the road under the drive's earlier frames alone, as a car has them",
}
#: The planes that turn the mount, and the key under which an output records what each gave
#: (``metrics.json``, ``summary.json``).
PLANE_RECORDS = {"lanes": "lane_pitch", "track": "track_plane", "track-past": "track_plane"}


def check_plane(plane: str) -> str:
    """``plane`` if it names one of ``PLANES``; ValueError otherwise."""
    if plane not in PLANES:
        raise ValueError(f"unknown plane {plane!r}; expected one of {list(PLANES)}")
    return plane
