"""A trained model on one image: the camera of a user's image (``camera_file``), the
reconstruction and what it writes (``reconstruct``, ``outputs``), and test-time
optimisation of its Gaussians (``refine``)."""
