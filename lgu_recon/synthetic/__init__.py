"""Synthetic sequences with exact poses and depth: a textured room, ray cast in numpy.

The scene is a closed room (floor, ceiling, four walls) holding boxes, a pillar and two panels, all
made of planar rectangles with procedural textures (multi-scale noise, blobs, strokes and letters;
colourful, high contrast, nowhere flat or periodic), so that a dense optical-flow tracker sees a
sequence like a real one.  Frames are ray cast in numpy: a pinhole ray per sample, the nearest
rectangle hit, a mip-mapped (trilinear) texture lookup and ``s x s`` supersampling per pixel; the
depth of a pixel is that of the ray through its centre.

Conventions: intrinsics ``[fx fy cx cy]``, pixel centres at integer coordinates; camera frame x
right, y down, z forward; the world frame is y down as well (floor at ``y = FLOOR_Y``, ceiling at
``y = CEILING_Y``; the camera paths start at the origin looking roughly along +z); poses are
camera-to-world ``[tx ty tz qx qy qz qw]`` (Hamilton, scalar last, ``qw >= 0``); depth is the
camera-frame z in metres.

Use :func:`render_sequence` for frames plus ground truth and :func:`write_tum_folder` to store
them like the datasets the project reads; :func:`ground_truth_flow`, :func:`sample_surface` and
:func:`surface_distance` give references to measure tracking and reconstruction against.

Modules: :mod:`.scene` (the room, textures, camera paths, pose helpers), :mod:`.render` (ray
casting, sequences, TUM-style folders), :mod:`.truth` (the references), :mod:`.sensor` (a depth
sensor's artefacts: :func:`flying_pixels`, :func:`sensor_depth` with a :class:`DepthNoise`); this
package is their public face.
"""
from .render import SyntheticSequence, render, render_sequence, write_tum_folder
from .scene import (BOXES, CEILING_Y, DEPTH_SCALE, FLOOR_Y, PANELS, ROOM_X, ROOM_Z, TEXEL_SIZE,
                    WALK_PERIOD, Scene, camera_path, intrinsics_for, make_scene, make_texture,
                    matrix_to_pose, pose_to_matrix)
from .sensor import DepthNoise, flying_pixels, incidence_cosine, sensor_depth
from .truth import backproject, ground_truth_flow, project, sample_surface, surface_distance

__all__ = ["BOXES", "CEILING_Y", "DEPTH_SCALE", "FLOOR_Y", "PANELS", "ROOM_X", "ROOM_Z", "TEXEL_SIZE",
           "WALK_PERIOD", "DepthNoise", "Scene", "SyntheticSequence", "backproject", "camera_path",
           "flying_pixels", "ground_truth_flow", "incidence_cosine", "intrinsics_for", "make_scene",
           "make_texture", "matrix_to_pose", "pose_to_matrix", "project", "render",
           "render_sequence", "sample_surface", "sensor_depth", "surface_distance",
           "write_tum_folder"]
