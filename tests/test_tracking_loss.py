"""Never silently wrong: a frame is placed correctly or marked lost, and the user is told.

Each test edits a copy of the shipped synthetic room (30 frames, monocular) the way real input
goes wrong, runs the CLI, and checks the statuses in report.json, the trajectory, the exit code
and, against the room's ground truth, that every frame reported as placed is where it should be.
"""

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from lgu_recon.cli import main
from lgu_recon.eval.metrics import associate, path_length, umeyama
from lgu_recon.io.trajectory import read_tum

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "room"


def _copy(tmp_path: Path) -> Path:
    room = tmp_path / "room"
    shutil.copytree(EXAMPLE, room, ignore=shutil.ignore_patterns("depth", "depth.txt"))
    return room


def _frames(room: Path) -> list[Path]:
    return sorted((room / "rgb").glob("*.png"))


def _run(room: Path, out: Path):
    return CliRunner().invoke(main, [str(room), "--out", str(out), "--quiet", "--no-maps"],
                              catch_exceptions=False)


def _worst_error_over_path(out: Path, gt: Path, name: str = "trajectory.txt") -> float:
    """Largest position error of a placed frame after sim(3) alignment, over the true path."""
    est, ref = read_tum(out / name), read_tum(gt)
    ie, ir = associate(est.timestamps, ref.timestamps, 0.02)
    p_est, p_ref = est.positions()[ie], ref.positions()[ir]
    s, R, t = umeyama(p_est, p_ref, with_scale=True)
    err = np.linalg.norm(s * p_est @ R.T + t - p_ref, axis=1)
    return float(err.max() / path_length(ref.positions()))


def test_black_frames_are_lost_and_left_out(tmp_path):
    room = _copy(tmp_path)
    files = _frames(room)
    for f in files[12:15]:
        cv2.imwrite(str(f), np.zeros((240, 320, 3), np.uint8))
    r = _run(room, tmp_path / "out")
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    status = [f["status"] for f in report["per_frame"]]
    assert [i for i, s in enumerate(status) if s == "lost"] == [12, 13, 14]
    assert report["frames_placed"] == 27 and report["frame_status"]["lost"] == 3
    assert len(read_tum(tmp_path / "out" / "trajectory.txt").timestamps) == 27
    assert "placed 27 of 30 frames" in (tmp_path / "out" / "log.txt").read_text()
    assert "3 lost (frames 12, 13, 14)" in (tmp_path / "out" / "log.txt").read_text()
    # the rule is 5 % of the path; measured 0.65 % (the worst frame, next to the black ones)
    assert _worst_error_over_path(tmp_path / "out", room / "groundtruth.txt") < 0.0097


def test_repeated_frames_are_placed_where_they_were_taken(tmp_path):
    """A frozen stretch (frames 10-14 all repeat frame 10, as a stalled capture or a duplicated
    file gives): no motion to track there, so the repeats are filled at frame 10's pose, which
    is where the ground truth (following the images) puts them, and the rest is unaffected."""
    room = _copy(tmp_path)
    files = _frames(room)
    for f in files[11:15]:
        f.write_bytes(files[10].read_bytes())
    gt = [line for line in (room / "groundtruth.txt").read_text().splitlines() if not line.startswith("#")]
    (room / "groundtruth.txt").write_text("".join(
        f"{line.split()[0]} {' '.join(gt[10 if 10 <= i < 15 else i].split()[1:])}\n"
        for i, line in enumerate(gt)))
    r = _run(room, tmp_path / "out")
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["frames_placed"] == 30
    status = [f["status"] for f in report["per_frame"]]
    assert sum(s == "keyframe" for s in status[11:15]) <= 1  # no motion, no new keyframes
    est = read_tum(tmp_path / "out" / "trajectory.txt").positions()
    spread = np.linalg.norm(est[10:15] - est[10:15].mean(0), axis=1).max()
    assert spread / np.linalg.norm(est[9] - est[15]) < 0.0043  # measured 0.34 % of frames 9-15's step
    # the rule is 5 % of the path; measured 0.65 %
    assert _worst_error_over_path(tmp_path / "out", room / "groundtruth.txt") < 0.0097


def test_mostly_blank_input_fails_with_exit_3_and_writes_nothing(tmp_path):
    room = _copy(tmp_path)
    for f in _frames(room)[8:]:
        cv2.imwrite(str(f), np.zeros((240, 320, 3), np.uint8))
    r = CliRunner().invoke(main, [str(room), "--out", str(tmp_path / "out"), "--no-maps"],
                           catch_exceptions=False)
    assert r.exit_code == 3
    lines = [line for line in r.output.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and lines[0].startswith("error: tracking failed: ")
    assert "of 30 frames" in lines[0] and "lost" in lines[0]
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob(".out*"))


def test_shuffled_frames_do_not_claim_wrong_poses(tmp_path):
    """The room's frames in a random order under their original timestamps: dense tracking has
    no prediction for the jumps, so the frames it cannot follow (their flow from the last
    keyframe explains little: keyframe candidates) are placed by features; every frame the run
    reports as placed must be within 5 % of the path of where it belongs."""
    room = _copy(tmp_path)
    files = _frames(room)
    images = [f.read_bytes() for f in files]
    order = np.random.default_rng(0).permutation(len(files))
    gt_lines = [line for line in (room / "groundtruth.txt").read_text().splitlines()
                if not line.startswith("#")]
    for f, k in zip(files, order):
        f.write_bytes(images[k])
    # the ground truth follows the images: frame i now shows what frame order[i] showed
    stamps = [line.split()[0] for line in gt_lines]
    poses = [line.split()[1:] for line in gt_lines]
    (room / "groundtruth.txt").write_text(
        "".join(f"{stamps[i]} {' '.join(poses[k])}\n" for i, k in enumerate(order)))
    r = _run(room, tmp_path / "out")
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["frames_placed"] == 30  # measured: 19 keyframes, 10 filled, 1 registered
    # measured: 12 keyframes and 1 filled frame placed by features
    by_features = report["events"]["keyframe_placed_by_features"] + report["frame_status"]["registered"]
    assert by_features >= 9
    # measured: 12 keyframe candidates the motion filter's flow lost track of, 2 of them confirmed
    # by SIFT as tracked, 10 placed by features
    assert report["events"]["unfollowed"] + report["events"]["unfollowed_confirmed"] >= 8
    assert report["events"]["unordered"] == 1  # and the log says so (measured: 12 of the 30):
    said = re.search(r"look out of order: (\d+) of the 30 placed", (tmp_path / "out" / "log.txt").read_text())
    assert said and int(said.group(1)) >= 8
    worst = _worst_error_over_path(tmp_path / "out", room / "groundtruth.txt")
    assert worst < 0.00022  # measured 0.015 %


def test_a_cut_starts_a_new_segment(tmp_path):
    """The room's first 15 frames, then 15 of another room (a cut in an edited video): two
    segments, each in its own world frame and its own files, each right against its own truth,
    each with its points and its COLMAP model (sparse/0 and sparse/1)."""
    from lgu_recon.synthetic import render_sequence, write_tum_folder

    room = _copy(tmp_path)
    other = render_sequence(15, size=(240, 320), seed=3)
    write_tum_folder(other, tmp_path / "other", depth=False)
    files = _frames(room)
    for f, g in zip(files[15:], _frames(tmp_path / "other")):
        f.write_bytes(g.read_bytes())
    gt = [line for line in (room / "groundtruth.txt").read_text().splitlines() if not line.startswith("#")]
    gt_other = [line for line in (tmp_path / "other" / "groundtruth.txt").read_text().splitlines()
                if not line.startswith("#")]
    (tmp_path / "gt0.txt").write_text("\n".join(gt[:15]) + "\n")
    (tmp_path / "gt1.txt").write_text("".join(f"{a.split()[0]} {' '.join(b.split()[1:])}\n"
                                              for a, b in zip(gt[15:], gt_other)))
    out = tmp_path / "out"
    r = CliRunner().invoke(main, [str(room), "--out", str(out), "--quiet", "--no-mesh"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    report = json.loads((out / "report.json").read_text())
    segments = report["segments"]
    assert len(segments) == 2
    assert sorted((s["first"], s["last"]) for s in segments) == [(0, 14), (15, 29)]
    assert [f["segment"] for f in report["per_frame"]].count(-1) == 0
    first = {s["first"]: s["trajectory"] for s in segments}
    assert set(first.values()) == {"trajectory.txt", "trajectory_1.txt"}
    assert (out / "trajectory.txt").read_text().startswith("# segment 0 of 2")
    # the rule is 5 % of the path; measured 0.16 % (segment of frames 0-14), 0.11 % (15-29)
    for start, gt_file, bound in ((0, "gt0.txt", 0.0024), (15, "gt1.txt", 0.0016)):
        assert len(read_tum(out / first[start]).timestamps) == 15
        assert _worst_error_over_path(out, tmp_path / gt_file, first[start]) < bound
    import pycolmap

    sparse = [report["sparse"], *report["sparse"]["segments"]]
    for k, name in enumerate(("points.ply", "points_1.ply")):
        model = pycolmap.Reconstruction(str(out / "sparse" / str(k)))
        # measured 2553 and 2586 points
        assert model.num_reg_images() == 15 and model.num_points3D() == sparse[k]["points3D"] > 1700, model.summary()
        assert (out / name).is_file()
    assert sparse[1]["model"] == "sparse/1"
    assert "2 unconnected segments" in (out / "log.txt").read_text()
