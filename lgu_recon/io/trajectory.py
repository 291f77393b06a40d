"""Camera trajectories and the TUM text format.

A TUM trajectory file has one pose per line, ``timestamp tx ty tz qx qy qz qw``, separated by
whitespace; ``#`` starts a comment line.  Poses are camera-to-world, the quaternion is Hamilton
with the scalar last (the same order as :class:`scipy.spatial.transform.Rotation`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lgu_recon.errors import InputError
from lgu_recon.io.atomic import write_text_atomic

TUM_COLUMNS = "timestamp tx ty tz qx qy qz qw"


@dataclass
class Trajectory:
    """A timed sequence of camera-to-world poses.

    Attributes:
        timestamps: ``(N,)`` float64 seconds.
        poses: ``(N, 7)`` float64 ``[tx ty tz qx qy qz qw]``, camera-to-world, unit quaternions.
    """

    timestamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64)
        if self.poses.shape != (len(self.timestamps), 7):
            raise ValueError(
                f"poses must have shape ({len(self.timestamps)}, 7), got {self.poses.shape}"
            )

    def __len__(self) -> int:
        return len(self.timestamps)

    def positions(self) -> np.ndarray:
        """Camera centres in world coordinates, ``(N, 3)``."""
        return self.poses[:, :3].copy()

    def matrices(self) -> np.ndarray:
        """Camera-to-world homogeneous matrices, ``(N, 4, 4)``."""
        T = np.tile(np.eye(4), (len(self), 1, 1))
        if len(self):
            T[:, :3, :3] = Rotation.from_quat(self.poses[:, 3:]).as_matrix()
            T[:, :3, 3] = self.poses[:, :3]
        return T

    @staticmethod
    def from_matrices(timestamps: np.ndarray, T: np.ndarray) -> Trajectory:
        """Build a trajectory from ``(N,)`` timestamps and ``(N, 4, 4)`` camera-to-world matrices.

        The rotation blocks are projected onto the nearest rotation; quaternions get ``qw >= 0``.
        """
        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        quats = Rotation.from_matrix(T[:, :3, :3]).as_quat() if len(T) else np.zeros((0, 4))
        quats[quats[:, 3] < 0] *= -1.0
        return Trajectory(timestamps, np.concatenate([T[:, :3, 3], quats], axis=1))


def _parse_tum_line(path: Path, lineno: int, line: str) -> list[float]:
    """Parse one non-comment TUM line into 8 finite floats with a non-zero quaternion."""
    fields = line.split()
    if len(fields) != 8:
        raise InputError(
            f"{path}: line {lineno}: expected 8 columns ({TUM_COLUMNS}), got {len(fields)}; "
            "fix or remove this line"
        )
    try:
        values = [float(f) for f in fields]
    except ValueError:
        raise InputError(
            f"{path}: line {lineno}: non-numeric value in {line.strip()[:80]!r}; "
            f"expected 8 numbers ({TUM_COLUMNS})"
        ) from None
    if not all(math.isfinite(v) for v in values):
        raise InputError(
            f"{path}: line {lineno}: non-finite value (nan/inf) in {line.strip()[:80]!r}; "
            "fix or remove this line"
        )
    if math.hypot(*values[4:]) == 0.0:
        raise InputError(
            f"{path}: line {lineno}: quaternion qx qy qz qw is all zeros; "
            "write a unit quaternion (0 0 0 1 for no rotation)"
        )
    return values


def read_tum(path: Path) -> Trajectory:
    """Read a TUM trajectory file; quaternions are normalised.

    Blank lines and lines starting with ``#`` are skipped.

    Raises:
        InputError: the file is missing or unreadable, holds no poses, or has a malformed line
            (the message names the file and the line number).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: trajectory file not found; check the path") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(
            f"{path}: cannot read trajectory file ({exc.__class__.__name__}); "
            f"pass a TUM text file ({TUM_COLUMNS})"
        ) from None
    rows = [
        _parse_tum_line(path, lineno, line)
        for lineno, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not rows:
        raise InputError(
            f"{path}: no poses found; expected one line per pose: {TUM_COLUMNS}"
        )
    data = np.array(rows, dtype=np.float64)
    poses = data[:, 1:]
    poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    return Trajectory(data[:, 0], poses)


def write_tum(path: Path, traj: Trajectory, header: str | None = None) -> None:
    """Write ``traj`` as a TUM file (one line per pose, after ``header`` as ``#`` comment
    lines if given), atomically."""
    comments = [f"# {line}" for line in header.splitlines()] if header else []
    lines = comments + [
        f"{t:.6f} " + " ".join(f"{v:.9g}" for v in pose)
        for t, pose in zip(traj.timestamps, traj.poses)
    ]
    write_text_atomic(path, "".join(line + "\n" for line in lines))
