"""Mapping: a drive's frames placed by their INS/GNSS poses and fused into one georeferenced
road map (``bevgs map``).

Data flow (shapes per frame; R x C is the map)::

    INS records (all, small) --grid.plan_grid--> MapGrid: origin LLA, heading, 3 cm cells, R x C
    for each frame (streamed, one at a time; build.build_map):
        image --model--> elevation, uncertainty [164, 64] cm, Gaussians [N, ...]
        placement.FramePlacement: vertical frame -> ENU -> map frame
        every geometry cell as f x f samples --bin--> this frame's mean per map cell
        fusion.MapAccumulator += weight * height, weight, ... (flat [R * C] arrays)
    MapAccumulator.result() -> fusion.FusedMap (elevation, uncertainty, count, colour, GT, errors,
        the relief on each frame's grid: bevgs.metrics.geometry's relief gain and correlation)
    outputs.write_map_outputs: map.npy, map.tif, orthophoto, map.ply, overview

Modules: ``placement`` (a frame's pose on the map, the camera poses), ``grid`` (the map's
cells, a ``frames.Grid``, and their planning), ``fusion`` (the per-cell weighted means),
``build`` (the loop over the frames, the ``--track-plane`` mounts, memory probes),
``outputs`` (the files). The drive itself is read by ``bevgs.data.drive``; the model runs
on a frame in ``bevgs.infer.drive``, which ``build.build_map`` is handed, so that mapping
needs no model code and the viewer (``bevgs.infer``) can read a map's grid.

May import: bevgs.frames, bevgs.fileio, bevgs.data, bevgs.render, bevgs.plane, bevgs.metrics
"""
