"""Tests for lgu_recon.io.trajectory: the Trajectory class and TUM reading/writing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lgu_recon.errors import InputError
from lgu_recon.eval.metrics import path_length
from lgu_recon.io.trajectory import Trajectory, read_tum, write_tum

SHARED = Path(__file__).resolve().parents[2] / "shared"
KITTI_GT = SHARED / "data" / "kitti07_first160" / "groundtruth.txt"


def random_trajectory(n: int, seed: int = 0) -> Trajectory:
    """``n`` random poses at 10 Hz with unit quaternions of both signs of qw."""
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    poses = np.concatenate([rng.normal(scale=20.0, size=(n, 3)), quats], axis=1)
    return Trajectory(1234.5 + 0.1 * np.arange(n), poses)


def test_round_trip(tmp_path: Path) -> None:
    traj = random_trajectory(50)
    path = tmp_path / "traj.txt"
    write_tum(path, traj)
    assert not (tmp_path / "traj.txt.tmp").exists()
    assert len(path.read_text().splitlines()) == 50
    back = read_tum(path)
    assert len(back) == 50
    # the file keeps 6 decimals of time and 9 significant digits of the pose
    np.testing.assert_allclose(back.timestamps, traj.timestamps, atol=1e-6)  # measured 0
    # measured 4.1e-9 relative (the 9-digit rounding, at most 5e-9)
    np.testing.assert_allclose(back.poses[:, :3], traj.poses[:, :3], rtol=5.5e-9, atol=0)
    # measured 6.2e-10 (rounding to 9 digits, then normalised)
    np.testing.assert_allclose(back.poses[:, 3:], traj.poses[:, 3:], rtol=0, atol=9e-10)


def test_write_replaces_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "traj.txt"
    path.write_text("old content that is longer than the new one\n" * 100)
    write_tum(path, random_trajectory(3))
    assert len(read_tum(path)) == 3


def test_read_skips_comments_and_normalises(tmp_path: Path) -> None:
    path = tmp_path / "t.txt"
    path.write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        "\n"
        "0.0 1 2 3 0 0 0 2\n"
        "   # indented comment\n"
        "0.1\t4 5 6 0 0 3 4\n"
    )
    traj = read_tum(path)
    np.testing.assert_array_equal(traj.timestamps, [0.0, 0.1])
    np.testing.assert_allclose(traj.poses[0], [1, 2, 3, 0, 0, 0, 1])
    np.testing.assert_allclose(traj.poses[1], [4, 5, 6, 0, 0, 0.6, 0.8])
    np.testing.assert_array_equal(traj.positions(), [[1, 2, 3], [4, 5, 6]])


def test_matrices_and_from_matrices(tmp_path: Path) -> None:
    traj = random_trajectory(20, seed=1)
    T = traj.matrices()
    assert T.shape == (20, 4, 4)
    np.testing.assert_allclose(T[:, :3, 3], traj.positions())
    np.testing.assert_allclose(T[:, 3], np.tile([0, 0, 0, 1.0], (20, 1)))
    np.testing.assert_allclose(
        T[:, :3, :3], Rotation.from_quat(traj.poses[:, 3:]).as_matrix(), atol=1e-12
    )
    back = Trajectory.from_matrices(traj.timestamps, T)
    assert np.all(back.poses[:, 6] >= 0)
    # q and -q are the same rotation: compare up to sign.
    sign = np.sign(np.sum(back.poses[:, 3:] * traj.poses[:, 3:], axis=1, keepdims=True))
    # measured 1.1e-16 and 2.8e-16, float rounding
    np.testing.assert_allclose(back.poses[:, 3:] * sign, traj.poses[:, 3:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.matrices(), T, rtol=0, atol=1e-12)


def test_empty_trajectory() -> None:
    empty = Trajectory.from_matrices(np.zeros(0), np.zeros((0, 4, 4)))
    assert len(empty) == 0
    assert empty.matrices().shape == (0, 4, 4)


def test_bad_shape_is_rejected() -> None:
    with pytest.raises(ValueError, match="shape"):
        Trajectory(np.zeros(3), np.zeros((3, 6)))


@pytest.mark.parametrize(
    ("content", "line", "fragment"),
    [
        ("0 0 0 0 0 0 0 1\n0 0 0 0 0 0 1\n", 2, "expected 8 columns"),
        ("# header\n0 0 0 0 0 0 0 1 9\n", 2, "got 9"),
        ("0 0 0 0 0 0 0 1\n\n0.1 0 0 x 0 0 0 1\n", 3, "non-numeric"),
        ("0 0 0 nan 0 0 0 1\n", 1, "non-finite"),
        ("0 0 0 0 0 0 0 inf\n", 1, "non-finite"),
        ("0 0 0 0 0 0 0 0\n", 1, "all zeros"),
    ],
)
def test_bad_line(tmp_path: Path, content: str, line: int, fragment: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(InputError) as info:
        read_tum(path)
    message = str(info.value)
    assert str(path) in message
    assert f"line {line}:" in message
    assert fragment in message
    assert "\n" not in message


@pytest.mark.parametrize("content", ["", "\n\n", "# only a comment\n# timestamp tx ty tz\n"])
def test_empty_file(tmp_path: Path, content: str) -> None:
    path = tmp_path / "empty.txt"
    path.write_text(content)
    with pytest.raises(InputError, match="no poses found") as info:
        read_tum(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope" / "trajectory.txt"
    with pytest.raises(InputError, match="not found") as info:
        read_tum(path)
    assert str(path) in str(info.value)


def test_directory_and_binary_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read") as info:
        read_tum(tmp_path)
    assert str(tmp_path) in str(info.value)
    binary = tmp_path / "image.png"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    with pytest.raises(InputError, match="cannot read"):
        read_tum(binary)


def test_kitti_ground_truth() -> None:
    if not KITTI_GT.is_file():
        pytest.skip(f"shared data not found at {KITTI_GT}")
    traj = read_tum(KITTI_GT)
    assert len(traj) == 160
    assert np.all(np.diff(traj.timestamps) > 0)
    # measured 2.2e-16, float rounding
    np.testing.assert_allclose(np.linalg.norm(traj.poses[:, 3:], axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj.matrices()[0], np.eye(4), rtol=0, atol=1e-12)  # measured 0
    assert path_length(traj.positions()) == pytest.approx(90.6, abs=0.1)
