"""A trained model on one image: the camera of a user's image (``camera_file``), the
reconstruction and what it writes (``reconstruct``, ``outputs``), and test-time
optimisation of its Gaussians (``refine``); a drive's frames through the model for a map
(``drive``; the map itself is ``bevgs.mapping``'s); the local web viewer of a reconstruction, a drive
map or a PLY (``viewer`` reads the scene, ``viewer_server`` serves it, ``browser_check`` opens
its page in a headless browser).

May import: bevgs.config, bevgs.data, bevgs.device, bevgs.figures, bevgs.fileio, bevgs.frames, bevgs.losses, bevgs.mapping, bevgs.metrics, bevgs.model, bevgs.plane, bevgs.render, bevgs.rig, bevgs.sweep, bevgs.validate
"""
