# bevgs camera file: the camera of one image, for `bevgs reconstruct IMAGE --camera camera.yaml`.
# K uses the OpenCV convention (pixel centres at integer coordinates) and refers to an
# image of width x height pixels. This one is an RSRD half-resolution left camera.
width: 960
height: 540
K: [[1001.46162, 0.0, 499.22937],
    [0.0, 1001.46162, 260.07991],
    [0.0, 0.0, 1.0]]
camera_height: 1.10   # m above the road surface under the car (any height: the outputs are scaled to it)
pitch_deg: 19.0       # downward tilt of the optical axis (positive = looking down)
roll_deg: 0.3         # rotation about the optical axis
baseline: 0.1187945   # m, optional: the right camera of a stereo pair
