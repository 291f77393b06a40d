"""Render the shipped example sequence ``examples/room/``.

The example is the synthetic textured room of :mod:`lgu_recon.synthetic` (seed 0): the first
``N_FRAMES`` frames of the ``walk`` camera path (the camera walks sideways and forward along an
ellipse, about 9 cm and 3-10 px of image motion a frame, turning gently), 240x320 pixels, 60 deg
horizontal field of view, timestamps at 30 Hz, with metric depth.  It is written as a TUM-style
folder like the datasets under ``shared/data``:

- ``rgb/NNNNNN.png`` and ``rgb.txt`` (``timestamp rgb/NNNNNN.png``),
- ``depth/NNNNNN.png`` (16-bit, metres * 5000) and ``depth.txt``,
- ``calib.txt`` (``fx fy cx cy``) and ``groundtruth.txt`` (TUM, camera-to-world).

``N_FRAMES`` is 30 rather than 60 because frames of this richly textured scene compress poorly
(about 180 KB of PNG each) and the folder should stay under about 6 MB.  Rendering is
deterministic: running this script again rewrites the same files.

Run from anywhere:  python examples/make_example.py
"""

import shutil
from pathlib import Path

import numpy as np

from lgu_recon.synthetic import render_sequence, write_tum_folder

N_FRAMES = 30
OUT = Path(__file__).resolve().parent / "room"

seq = render_sequence(n_frames=N_FRAMES, size=(240, 320), hfov_deg=60.0, path="walk", seed=0)
if OUT.exists():
    shutil.rmtree(OUT)
write_tum_folder(seq, OUT, depth=True)

files = sorted(p for p in OUT.rglob("*") if p.is_file())
size_mb = sum(p.stat().st_size for p in files) / 1e6
path_m = np.linalg.norm(np.diff(seq.poses_c2w[:, :3], axis=0), axis=1).sum()
print(f"wrote {OUT}: {len(files)} files, {size_mb:.1f} MB")
print(f"  {N_FRAMES} frames 240x320 with depth, fx fy cx cy = {seq.intrinsics.round(4).tolist()}")
print(f"  camera path {path_m:.2f} m, depth {seq.depths.min():.2f}-{seq.depths.max():.2f} m")
