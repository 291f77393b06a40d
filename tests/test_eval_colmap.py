"""COLMAP models -> trajectories: exact poses from binary and text models built in code, name
matching, model sub-folders, dataset timestamps, and every error case (one-line InputError)."""

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from lgu_recon.errors import InputError
from lgu_recon.eval.colmap import image_timestamps, read_colmap_trajectory

N_IMAGES = 6
UNREGISTERED_ID = 99


def _poses(seed: int = 0, n: int = N_IMAGES) -> list[np.ndarray]:
    """``n`` random cam_from_world 4x4 matrices."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.uniform(-1.5, 1.5, 3)).as_matrix()
        T[:3, 3] = rng.uniform(-5, 5, 3)
        out.append(T)
    return out


def _rigid(T: np.ndarray) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3].copy())


def build_model(
    names: list[str], cam_from_world: list[np.ndarray], unregistered: str | None = None
) -> pycolmap.Reconstruction:
    """A model with one PINHOLE camera and one registered image per name.

    Even image ids are registered through ``add_image_with_trivial_frame(image, pose)``, odd ones
    by setting the frame's ``rig_from_world`` and ``register_frame`` (the two 4.x routes).
    Image ids run backwards so that id order differs from time order.
    """
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        model="PINHOLE", width=320, height=240, params=[277.0, 277.0, 159.5, 119.5], camera_id=1
    )
    rec.add_camera_with_trivial_rig(cam)
    for k, (name, T) in enumerate(zip(names, cam_from_world)):
        image_id = len(names) - k
        image = pycolmap.Image(name=name, camera_id=1, image_id=image_id)
        if image_id % 2 == 0:
            rec.add_image_with_trivial_frame(image, _rigid(T))
        else:
            rec.add_image_with_trivial_frame(image)
            rec.frames[image_id].rig_from_world = _rigid(T)
            rec.register_frame(image_id)
    if unregistered is not None:
        image = pycolmap.Image(name=unregistered, camera_id=1, image_id=UNREGISTERED_ID)
        rec.add_image_with_trivial_frame(image)
    return rec


def write_model(rec: pycolmap.Reconstruction, folder: Path, fmt: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "bin":
        rec.write_binary(str(folder))
    else:
        rec.write_text(str(folder))
    return folder


def expected_c2w(cam_from_world: list[np.ndarray]) -> np.ndarray:
    return np.stack([np.linalg.inv(T) for T in cam_from_world])


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_exact_poses_sorted_by_time(tmp_path, fmt):
    names = [f"rgb/{i:06d}.png" for i in range(N_IMAGES)]
    poses = _poses()
    rec = build_model(names, poses, unregistered="rgb/000099.png")
    assert len(rec.reg_image_ids()) == N_IMAGES
    model = write_model(rec, tmp_path / "sparse", fmt)
    assert (model / f"images.{fmt}").is_file()
    # Timestamps reverse the name order, so sorting by time must reorder the poses.
    stamps = {name: 10.0 - 0.5 * i for i, name in enumerate(names)}
    stamps["rgb/000099.png"] = 0.0
    traj = read_colmap_trajectory(model, stamps)
    assert len(traj) == N_IMAGES
    order = list(range(N_IMAGES))[::-1]
    np.testing.assert_allclose(traj.timestamps, [stamps[names[i]] for i in order])
    want = expected_c2w(poses)[order]
    # measured 4.4e-15, float rounding
    np.testing.assert_allclose(traj.matrices(), want, rtol=0, atol=1e-12)
    assert np.all(traj.poses[:, 6] >= 0)
    # measured 1.1e-16, float rounding
    np.testing.assert_allclose(np.linalg.norm(traj.poses[:, 3:], axis=1), 1.0, rtol=0, atol=1e-12)


def test_accepts_str_path_and_camera_centres(tmp_path):
    names = [f"{i:04d}.jpg" for i in range(N_IMAGES)]
    poses = _poses(seed=3)
    model = write_model(build_model(names, poses), tmp_path / "m", "bin")
    traj = read_colmap_trajectory(str(model), {n: float(i) for i, n in enumerate(names)})
    centres = np.stack([-T[:3, :3].T @ T[:3, 3] for T in poses])
    # measured 1.8e-15, float rounding
    np.testing.assert_allclose(traj.positions(), centres, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "model_names, stamp_names",
    [
        (["rgb/0000.png", "rgb/0001.png", "rgb/0002.png"], ["0000.png", "0001.png", "0002.png"]),
        (["0000.png", "0001.png", "0002.png"], ["rgb/0000.png", "rgb/0001.png", "rgb/0002.png"]),
        (["./rgb/0000.png", "rgb\\0001.png", "rgb//0002.png"],
         ["rgb/0000.png", "rgb/0001.png", "rgb/0002.png"]),
    ],
)
def test_name_matching_with_and_without_folder(tmp_path, model_names, stamp_names):
    poses = _poses(seed=1, n=3)
    model = write_model(build_model(model_names, poses), tmp_path / "m", "txt")
    traj = read_colmap_trajectory(model, {n: 2.0 * i for i, n in enumerate(stamp_names)})
    np.testing.assert_allclose(traj.timestamps, [0.0, 2.0, 4.0])
    # measured 8.9e-16, float rounding
    np.testing.assert_allclose(traj.matrices(), expected_c2w(poses), rtol=0, atol=1e-12)


def test_ambiguous_file_name_needs_exact_match(tmp_path):
    poses = _poses(seed=2, n=3)
    model = write_model(build_model(["a/x.png", "b/x.png", "y.png"], poses), tmp_path / "m", "bin")
    stamps = {"a/x.png": 1.0, "b/x.png": 2.0, "c/y.png": 3.0}
    traj = read_colmap_trajectory(model, stamps)
    np.testing.assert_allclose(traj.timestamps, [1.0, 2.0, 3.0])
    # Only the folder-less model name "x.png" would be ambiguous: it is skipped, not guessed.
    model2 = write_model(build_model(["x.png", "y.png", "z.png"], poses), tmp_path / "m2", "bin")
    traj2 = read_colmap_trajectory(model2, {"a/x.png": 1.0, "b/x.png": 2.0, "y.png": 3.0,
                                            "z.png": 4.0})
    np.testing.assert_allclose(traj2.timestamps, [3.0, 4.0])


def test_unmatched_images_are_left_out(tmp_path):
    names = [f"{i}.png" for i in range(N_IMAGES)]
    poses = _poses(seed=4)
    model = write_model(build_model(names, poses), tmp_path / "m", "bin")
    traj = read_colmap_trajectory(model, {"1.png": 1.0, "4.png": 4.0, "other.png": 9.0})
    np.testing.assert_allclose(traj.timestamps, [1.0, 4.0])
    # measured 1.3e-15, float rounding
    np.testing.assert_allclose(traj.matrices(), expected_c2w(poses)[[1, 4]], rtol=0, atol=1e-12)


def test_numbered_subfolders_pick_largest(tmp_path):
    names = [f"{i:03d}.png" for i in range(N_IMAGES)]
    poses = _poses(seed=5)
    sparse = tmp_path / "sparse"
    write_model(build_model(names[:2], poses[:2]), sparse / "0", "bin")
    write_model(build_model(names, poses), sparse / "1", "txt")
    traj = read_colmap_trajectory(sparse, {n: float(i) for i, n in enumerate(names)})
    assert len(traj) == N_IMAGES
    # measured 8.9e-16, float rounding
    np.testing.assert_allclose(traj.matrices(), expected_c2w(poses), rtol=0, atol=1e-12)


def _assert_one_line(exc_info, *fragments):
    message = str(exc_info.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message


def test_missing_folder(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(InputError) as e:
        read_colmap_trajectory(missing, {"a.png": 0.0})
    _assert_one_line(e, str(missing), "not found")


def test_folder_without_model(tmp_path):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    (tmp_path / "empty" / "notes.txt").write_text("hi")
    with pytest.raises(InputError) as e:
        read_colmap_trajectory(tmp_path / "empty", {"a.png": 0.0})
    _assert_one_line(e, str(tmp_path / "empty"), "no COLMAP model")


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_corrupt_model(tmp_path, fmt):
    model = write_model(build_model(["a.png", "b.png"], _poses(n=2)), tmp_path / "m", fmt)
    images = model / f"images.{fmt}"
    if fmt == "bin":
        images.write_bytes(b"\x07" * 37)
    else:
        images.write_text(images.read_text() + "garbage line that is not an image\n")
    with pytest.raises(InputError) as e:
        read_colmap_trajectory(model, {"a.png": 0.0, "b.png": 1.0})
    _assert_one_line(e, str(model), "unreadable")


def test_no_name_matches(tmp_path):
    model = write_model(build_model(["a.png", "b.png"], _poses(n=2)), tmp_path / "m", "bin")
    with pytest.raises(InputError) as e:
        read_colmap_trajectory(model, {"rgb/c.png": 0.0, "d.png": 1.0})
    _assert_one_line(e, str(model), "none of the 2 registered images")
    with pytest.raises(InputError) as e:
        read_colmap_trajectory(model, {})
    _assert_one_line(e, str(model))


def test_no_registered_images(tmp_path):
    model = write_model(build_model([], []), tmp_path / "m", "bin")
    with pytest.raises(InputError) as e:
        read_colmap_trajectory(model, {"a.png": 0.0})
    _assert_one_line(e, str(model), "no registered images")


# --- image_timestamps ------------------------------------------------------------------------


def _touch(folder: Path, names: list[str]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        (folder / name).write_bytes(b"")


def test_timestamps_from_rgb_txt(tmp_path):
    _touch(tmp_path / "rgb", ["a.png", "b.png"])
    (tmp_path / "rgb.txt").write_text("# timestamp filename\n1.5 rgb/b.png\n2.25 ./rgb/a.png\n")
    stamps = image_timestamps(tmp_path)
    assert stamps == {"rgb/b.png": 1.5, "rgb/a.png": 2.25}
    assert list(stamps) == ["rgb/b.png", "rgb/a.png"]


def test_timestamps_plain_folder_natural_sort(tmp_path):
    _touch(tmp_path, ["img10.png", "img2.png", "img1.jpg", "notes.txt", ".hidden.png"])
    stamps = image_timestamps(tmp_path)
    assert list(stamps.items()) == [("img1.jpg", 0.0), ("img2.png", 1.0), ("img10.png", 2.0)]


def test_timestamps_rgb_subfolder_without_list(tmp_path):
    _touch(tmp_path / "rgb", ["f_3.png", "f_20.png", "f_100.png"])
    stamps = image_timestamps(tmp_path)
    assert list(stamps.items()) == [("rgb/f_3.png", 0.0), ("rgb/f_20.png", 1.0),
                                    ("rgb/f_100.png", 2.0)]


def test_timestamps_follow_lgu_recon_for_numeric_names_and_times_txt(tmp_path):
    _touch(tmp_path / "num", ["1.5.png", "1.25.png", "3.png"])
    assert image_timestamps(tmp_path / "num") == {"1.25.png": 1.25, "1.5.png": 1.5, "3.png": 3.0}
    _touch(tmp_path / "timed", ["a.png", "b.png"])
    (tmp_path / "timed" / "times.txt").write_text("0.1\n0.2\n")
    assert image_timestamps(tmp_path / "timed") == {"a.png": 0.1, "b.png": 0.2}


def test_timestamps_errors(tmp_path):
    with pytest.raises(InputError) as e:
        image_timestamps(tmp_path / "missing")
    _assert_one_line(e, str(tmp_path / "missing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError) as e:
        image_timestamps(tmp_path / "empty")
    _assert_one_line(e, "no images")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "rgb.txt").write_text("zero rgb/a.png\n")
    with pytest.raises(InputError):
        image_timestamps(tmp_path / "bad")


def test_roundtrip_with_example_dataset_names(tmp_path):
    example = Path(__file__).resolve().parents[1] / "examples" / "room"
    stamps = image_timestamps(example)
    names = list(stamps)[:4]
    assert names[0] == "rgb/000000.png"
    poses = _poses(seed=7, n=4)
    model = write_model(build_model([Path(n).name for n in names], poses), tmp_path / "m", "bin")
    traj = read_colmap_trajectory(model, stamps)
    np.testing.assert_allclose(traj.timestamps, [stamps[n] for n in names])
    # measured 2.7e-15, float rounding
    np.testing.assert_allclose(traj.matrices(), expected_c2w(poses), rtol=0, atol=1e-12)


def test_eval_command_judges_a_colmap_model(tmp_path: Path) -> None:
    """``lgu-recon eval OUT --gt GT --colmap MODEL`` scores the model with the same metric."""
    from click.testing import CliRunner

    from lgu_recon.cli import main
    from lgu_recon.io.trajectory import Trajectory, read_tum, write_tum

    names = [f"rgb/{k:06d}.png" for k in range(6)]
    dataset = tmp_path / "dataset"
    dataset.mkdir()
    (dataset / "rgb.txt").write_text("".join(f"{k * 0.1:.6f} {n}\n" for k, n in enumerate(names)))
    cam_from_world = _poses(seed=3, n=6)
    gt = Trajectory.from_matrices(np.arange(6) * 0.1, expected_c2w(cam_from_world))
    write_tum(tmp_path / "gt.txt", gt)
    out = tmp_path / "out"
    out.mkdir()
    write_tum(out / "trajectory.txt", gt)
    model = write_model(build_model(names, cam_from_world), tmp_path / "model", "bin")
    r = CliRunner().invoke(main, ["eval", str(out), "--gt", str(tmp_path / "gt.txt"), "--colmap",
                                  str(model), "--images", str(dataset)])
    assert r.exit_code == 0, r.output
    assert "COLMAP model" in r.output
    data = json.loads((out / "eval.json").read_text())
    assert data["colmap"]["matched"] == 6 and data["colmap"]["ate_rmse"] < 4.7e-9  # measured 3.1e-9
    assert read_tum(out / "trajectory.txt").poses.shape == (6, 7)
