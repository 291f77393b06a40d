"""lgu-recon: offline 3D reconstruction with LGU-SLAM (a DROID-SLAM descendant)."""

__version__ = "0.1.0"
