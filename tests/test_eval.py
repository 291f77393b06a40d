"""Tests for lgu_recon.eval: association, alignment, ATE/RPE, plots and the run report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lgu_recon.errors import InputError
from lgu_recon.eval.metrics import (
    associate,
    ate,
    evaluate,
    path_length,
    rpe,
    rpe_per_metre,
    umeyama,
)
from lgu_recon.eval.plots import plot_trajectory
from lgu_recon.eval.report import evaluate_run, format_table
from lgu_recon.io.trajectory import Trajectory, read_tum, write_tum

SHARED = Path(__file__).resolve().parents[2] / "shared"
KITTI_GT = SHARED / "data" / "kitti07_first160" / "groundtruth.txt"


def curve(n: int = 100, seed: int = 0) -> Trajectory:
    """A smooth, non-planar drive at 10 Hz with rotations that vary along it."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 2.0 * np.pi, n)
    pos = np.stack([10 * np.sin(s), 2 * np.sin(3 * s), 15 * s], axis=1)
    rot = Rotation.from_rotvec(np.stack([0.1 * s, s, 0.05 * np.cos(s)], axis=1))
    rot = rot * Rotation.from_rotvec(rng.normal(scale=0.01, size=(n, 3)))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = rot.as_matrix()
    T[:, :3, 3] = pos
    return Trajectory.from_matrices(0.1 * np.arange(n), T)


def transformed(traj: Trajectory, s: float, R: np.ndarray, t: np.ndarray) -> Trajectory:
    """``traj`` moved by the similarity ``x -> s R x + t`` (camera orientations rotated by R)."""
    T = traj.matrices()
    T[:, :3, :3] = R @ T[:, :3, :3]
    T[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    return Trajectory.from_matrices(traj.timestamps, T)


def random_units(n: int, rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# --- umeyama -------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_umeyama_recovers_sim3(seed: int) -> None:
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(40, 3)) * [5.0, 2.0, 1.0]
    R_true = Rotation.random(random_state=seed).as_matrix()
    s_true = float(rng.uniform(0.1, 10.0))
    t_true = rng.normal(scale=10.0, size=3)
    dst = s_true * src @ R_true.T + t_true
    s, R, t = umeyama(src, dst, with_scale=True)
    # measured over the 5 seeds: s 2.2e-16 rel, R 1.3e-15, t 1.2e-14 (|t| up to 30): float rounding
    assert s == pytest.approx(s_true, rel=1e-12)
    np.testing.assert_allclose(R, R_true, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t, t_true, rtol=0, atol=1e-12)


def test_umeyama_recovers_se3_and_ignores_scale() -> None:
    rng = np.random.default_rng(7)
    src = rng.normal(size=(10, 3))
    R_true = Rotation.random(random_state=7).as_matrix()
    t_true = np.array([1.0, -2.0, 3.0])
    s, R, t = umeyama(src, src @ R_true.T + t_true, with_scale=False)
    assert s == 1.0
    np.testing.assert_allclose(R, R_true, rtol=0, atol=1e-12)  # measured 5.0e-16, float rounding
    np.testing.assert_allclose(t, t_true, rtol=0, atol=1e-12)  # measured 4.4e-16, float rounding
    # A scaled copy: without scale estimation the rotation is still exact.
    s, R, _ = umeyama(src, 3.0 * src @ R_true.T, with_scale=False)
    assert s == 1.0
    np.testing.assert_allclose(R, R_true, rtol=0, atol=1e-12)  # measured 4.4e-16, float rounding


def test_umeyama_never_returns_a_reflection() -> None:
    rng = np.random.default_rng(3)
    src = rng.normal(size=(30, 3))
    mirrored = src * [1.0, 1.0, -1.0]
    s, R, _ = umeyama(src, mirrored, with_scale=True)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)  # measured 1 - 6.7e-16, float rounding
    assert s > 0
    # Planar points mirrored through their plane are matched exactly by a proper rotation.
    planar = src * [1.0, 1.0, 0.0]
    s, R, t = umeyama(planar, planar * [1.0, 1.0, -1.0], with_scale=True)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)  # measured exactly 1.0
    # measured 8.9e-16, float rounding
    np.testing.assert_allclose(s * planar @ R.T + t, planar, rtol=0, atol=1e-12)


def test_umeyama_degenerate_input() -> None:
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)), with_scale=False)
    with pytest.raises(ValueError, match="coincide"):
        umeyama(np.ones((5, 3)), np.random.default_rng(0).normal(size=(5, 3)), with_scale=True)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)), with_scale=True)


# --- association ---------------------------------------------------------------------------


def test_associate_exact_and_offset() -> None:
    t = 0.1 * np.arange(20)
    ie, ir = associate(t, t)
    np.testing.assert_array_equal(ie, np.arange(20))
    np.testing.assert_array_equal(ir, np.arange(20))
    # Estimate clock starts 100 s later: the offset brings it back.
    ie, ir = associate(t + 100.0, t, offset=-100.0)
    np.testing.assert_array_equal(ie, np.arange(20))
    np.testing.assert_array_equal(ir, np.arange(20))
    assert len(associate(t + 100.0, t)[0]) == 0
    # A small constant lag inside the tolerance still matches frame for frame.
    ie, ir = associate(t + 0.015, t, max_diff=0.02)
    np.testing.assert_array_equal(ie, ir)
    assert len(ie) == 20


def test_associate_missing_frames_on_both_sides() -> None:
    t = 0.1 * np.arange(30)
    est_keep = np.setdiff1d(np.arange(30), [3, 4, 17])
    ref_keep = np.setdiff1d(np.arange(30), [0, 10, 29])
    ie, ir = associate(t[est_keep] + 0.003, t[ref_keep])
    common = np.intersect1d(est_keep, ref_keep)
    np.testing.assert_array_equal(est_keep[ie], common)
    np.testing.assert_array_equal(ref_keep[ir], common)


def test_associate_unsorted_input() -> None:
    rng = np.random.default_rng(1)
    t = 0.1 * np.arange(50)
    pe, pr = rng.permutation(50), rng.permutation(50)
    ie, ir = associate(t[pe], t[pr] + 0.001)
    assert len(ie) == 50
    np.testing.assert_array_equal(pe[ie], pr[ir])
    assert np.all(np.diff(t[pe][ie]) > 0)  # ordered by estimate time


def test_associate_tolerance_and_one_to_one() -> None:
    t_ref = np.array([0.0, 1.0, 2.0, 3.0])
    t_est = np.array([0.01, 0.015, 1.5, 2.03, 2.99])
    ie, ir = associate(t_est, t_ref, max_diff=0.02)
    # 0.01 wins ref 0 over 0.015 (one to one); 1.5 and 2.03 are too far.
    np.testing.assert_array_equal(ie, [0, 4])
    np.testing.assert_array_equal(ir, [0, 3])
    ie, ir = associate(t_est, t_ref, max_diff=0.05)
    np.testing.assert_array_equal(ie, [0, 3, 4])
    np.testing.assert_array_equal(ir, [0, 2, 3])
    with pytest.raises(ValueError):
        associate(t_est, t_ref, max_diff=-1.0)


def greedy_reference(t_est: np.ndarray, t_ref: np.ndarray, max_diff: float) -> set:
    """Brute force: all pairs within tolerance, closest first, each frame used once."""
    diff = np.abs(t_est[:, None] - t_ref[None, :])
    pairs = sorted(zip(*np.nonzero(diff <= max_diff)), key=lambda p: (diff[p], p[0], p[1]))
    used_e, used_r, out = set(), set(), set()
    for i, j in pairs:
        if i not in used_e and j not in used_r:
            used_e.add(i)
            used_r.add(j)
            out.add((int(i), int(j)))
    return out


@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("decimals", [None, 2])
def test_associate_matches_brute_force_greedy(seed: int, decimals: int | None) -> None:
    rng = np.random.default_rng(seed)
    t_est = rng.uniform(0, 10, size=rng.integers(5, 60))
    t_ref = rng.uniform(0, 10, size=rng.integers(5, 60))
    if decimals is not None:  # rounding creates duplicate timestamps and tied differences
        t_est, t_ref = np.round(t_est, decimals), np.round(t_ref, decimals)
    max_diff = float(rng.choice([0.05, 0.3, 2.0, 100.0]))
    ie, ir = associate(t_est, t_ref, max_diff)
    got = set(zip(ie.tolist(), ir.tolist()))
    assert len(set(ie.tolist())) == len(set(ir.tolist())) == len(ie)
    expected = greedy_reference(t_est, t_ref, max_diff)
    if decimals is None:
        assert got == expected
    else:  # ties may be broken differently, but the matched time differences agree
        np.testing.assert_allclose(
            sorted(abs(t_est[i] - t_ref[j]) for i, j in got),
            sorted(abs(t_est[i] - t_ref[j]) for i, j in expected),
        )


# --- ATE / RPE -----------------------------------------------------------------------------


def test_ate_constant_norm_offset() -> None:
    rng = np.random.default_rng(0)
    ref = curve(80)
    offset = 0.37 * random_units(80, rng)
    poses = ref.poses.copy()
    poses[:, :3] += offset
    est = Trajectory(ref.timestamps, poses)
    stats = ate(est.positions(), ref.positions())
    # measured: every statistic within 5.6e-17 of 0.37, std 1.6e-15, errors 6.8e-15: float rounding
    for key in ("rmse", "mean", "median", "max"):
        assert stats[key] == pytest.approx(0.37, abs=1e-12)
    assert stats["std"] == pytest.approx(0.0, abs=1e-12)
    result = evaluate(est, ref, align="none")
    assert result.ate_rmse == pytest.approx(0.37, abs=1e-12)
    assert result.scale == 1.0
    np.testing.assert_allclose(result.errors, 0.37, rtol=0, atol=1e-12)


def test_ate_stats_of_known_errors() -> None:
    ref = np.zeros((4, 3))
    est = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0], [0, 0, -4.0]])
    stats = ate(est, ref)  # measured: every statistic equals its exact value (float rounding)
    assert stats["rmse"] == pytest.approx(np.sqrt(30 / 4), rel=1e-12)
    assert stats["mean"] == pytest.approx(2.5, rel=1e-12)
    assert stats["median"] == pytest.approx(2.5, rel=1e-12)
    assert stats["max"] == pytest.approx(4.0, rel=1e-12)
    assert stats["std"] == pytest.approx(np.sqrt(1.25), rel=1e-12)


@pytest.mark.parametrize("align", ["sim3", "se3"])
def test_alignment_removes_a_similarity(align: str) -> None:
    ref = curve(120)
    s_true = 0.25 if align == "sim3" else 1.0
    R = Rotation.from_rotvec([0.3, -1.2, 0.7]).as_matrix()
    est = transformed(ref, s_true, R, np.array([5.0, -3.0, 40.0]))
    result = evaluate(est, ref, align=align)
    assert result.matched == 120
    # measured, worst of sim3/se3: ATE 5.4e-14, RPE 2.0e-14 m and 1.0e-14 deg per frame,
    # 1.0e-14 per metre, positions 6.8e-14 (coordinates up to 40 m): float rounding
    assert result.ate_rmse < 1e-12
    assert result.scale == pytest.approx(1.0 / s_true, rel=1e-12)  # measured exact
    assert result.rpe_trans_per_frame < 1e-12
    assert result.rpe_rot_deg_per_frame < 1e-12
    assert result.rpe_per_metre < 1e-12
    np.testing.assert_allclose(result.est_aligned, ref.positions(), rtol=0, atol=1e-12)
    # Without alignment the same estimate is far off.
    assert evaluate(est, ref, align="none").ate_rmse > 19.0  # measured 29.0 (sim3), 54.4 (se3)


def test_se3_cannot_fix_scale() -> None:
    ref = curve(60)
    est = transformed(ref, 2.0, np.eye(3), np.zeros(3))
    assert evaluate(est, ref, align="se3").ate_rmse > 19.0  # measured 28.6
    assert evaluate(est, ref, align="sim3").ate_rmse < 1e-12  # measured 1.6e-14, float rounding


def straight_line(n: int, step: float) -> np.ndarray:
    """``(n, 4, 4)`` identity-rotation poses ``step`` metres apart along z."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = step * np.arange(n)
    return T


def test_rpe_known_per_step_error() -> None:
    ref = straight_line(21, 1.0)
    est = straight_line(21, 1.1)  # every step 0.1 m too long
    trans, rot = rpe(est, ref)  # measured: exact up to 3e-16 (float rounding)
    assert trans == pytest.approx(0.1, abs=1e-12)
    assert rot == pytest.approx(0.0, abs=1e-9)
    assert rpe(est, ref, delta=4)[0] == pytest.approx(0.4, abs=1e-12)
    # Drift is 10 % whatever the segment length.
    for step in (1.0, 3.0, 2.5):
        assert rpe_per_metre(est, ref, metre_step=step) == pytest.approx(0.1, abs=1e-12)
    assert np.isnan(rpe_per_metre(est, ref, metre_step=100.0))
    with pytest.raises(ValueError):
        rpe(est, ref, delta=21)


def test_rpe_known_rotation_error() -> None:
    ref = np.tile(np.eye(4), (10, 1, 1))
    est = ref.copy()
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    angles = np.radians(2.0) * np.arange(10)[:, None]
    est[:, :3, :3] = Rotation.from_rotvec(angles * axis).as_matrix()
    trans, rot = rpe(est, ref)  # measured: trans 0, rot 2 + 4e-16 (float rounding)
    assert trans == pytest.approx(0.0, abs=1e-12)
    assert rot == pytest.approx(2.0, abs=1e-9)


def test_path_length() -> None:
    path = np.array([[0.0, 0, 0], [3, 4, 0], [3, 4, 12]])
    assert path_length(path) == pytest.approx(17.0, rel=1e-12)  # measured exactly 17.0
    assert path_length(np.zeros((1, 3))) == 0.0


# --- evaluate ------------------------------------------------------------------------------


def test_evaluate_with_missing_and_shifted_frames() -> None:
    ref = curve(100)
    keep = np.setdiff1d(np.arange(100), [5, 6, 7, 50])
    est = Trajectory(ref.timestamps[keep] + 0.004, ref.poses[keep])
    result = evaluate(est, ref, align="se3")
    assert (result.matched, result.n_est, result.n_ref) == (96, 96, 100)
    assert result.ate_rmse < 1e-12  # measured 2.3e-14, float rounding
    np.testing.assert_allclose(result.timestamps, est.timestamps)


def test_evaluate_too_few_matches() -> None:
    ref = curve(10)
    est = Trajectory(ref.timestamps + 5.0, ref.poses)
    with pytest.raises(InputError) as info:
        evaluate(est, ref, max_diff=0.02, est_name="out/trajectory.txt", ref_name="gt.txt")
    message = str(info.value)
    for fragment in ("out/trajectory.txt", "gt.txt", "0.02 s", "--max-diff"):
        assert fragment in message
    assert "\n" not in message
    with pytest.raises(ValueError, match="align"):
        evaluate(ref, ref, align="affine")


def test_evaluate_degenerate_estimate_for_sim3() -> None:
    ref = curve(10)
    poses = ref.poses.copy()
    poses[:, :3] = 0.0
    with pytest.raises(InputError, match="--align se3"):
        evaluate(Trajectory(ref.timestamps, poses), ref, align="sim3", est_name="est.txt")


def test_to_dict_is_json_scalars() -> None:
    ref = curve(30)
    result = evaluate(ref, ref, metre_step=1e6)  # no segment this long: rpe_per_metre is NaN
    d = result.to_dict()
    text = json.dumps(d, allow_nan=False)
    assert d["rpe_per_metre"] is None
    assert d["matched"] == 30 and d["align"] == "sim3"
    assert all(isinstance(v, (int, float, str, type(None))) for v in d.values())
    assert "errors" not in d and "est_aligned" not in d
    assert json.loads(text) == d


# --- plots and report ----------------------------------------------------------------------


def is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_trajectory(tmp_path: Path) -> None:
    traj = curve(50)
    keyframes = Trajectory(traj.timestamps[::5], traj.poses[::5])
    plot_trajectory(tmp_path / "traj.png", traj, keyframes=keyframes, title="test run")
    plot_trajectory(tmp_path / "plain.png", traj)
    assert is_png(tmp_path / "traj.png") and is_png(tmp_path / "plain.png")
    assert not list(tmp_path.glob("*.tmp"))


def test_evaluate_run_writes_json_and_png(tmp_path: Path) -> None:
    ref = curve(60)
    rng = np.random.default_rng(2)
    est = transformed(ref, 3.0, Rotation.from_rotvec([0, 0.5, 0]).as_matrix(), np.ones(3))
    est.poses[:, :3] += 0.01 * rng.normal(size=(60, 3))
    out = tmp_path / "model"
    out.mkdir()
    write_tum(out / "trajectory.txt", est)
    write_tum(tmp_path / "gt.txt", ref)
    result, _ = evaluate_run(out, tmp_path / "gt.txt", align="sim3")
    data = json.loads((out / "eval.json").read_text())
    assert data["matched"] == 60
    assert data["scale"] == pytest.approx(1 / 3, rel=2.9e-5)  # measured 1.93e-5 off (seeded noise)
    assert data["ate_rmse"] == pytest.approx(result.ate_rmse)
    assert 0 < result.ate_rmse < 0.0080  # measured 0.00535 (1 cm seeded noise)
    assert is_png(out / "eval.png")
    assert not list(out.glob("*.tmp"))
    table = format_table(result)
    assert "ATE RMSE" in table and "sim3" in table and "60" in table
    assert all(line.startswith("|") and line.endswith("|") for line in table.splitlines())


def test_evaluate_run_missing_trajectory(tmp_path: Path) -> None:
    write_tum(tmp_path / "gt.txt", curve(10))
    with pytest.raises(InputError, match="trajectory.txt"):
        evaluate_run(tmp_path / "empty_out", tmp_path / "gt.txt")


def test_kitti_ground_truth_against_scaled_copy(tmp_path: Path) -> None:
    if not KITTI_GT.is_file():
        pytest.skip(f"shared data not found at {KITTI_GT}")
    ref = read_tum(KITTI_GT)
    est = transformed(ref, 0.02, Rotation.from_rotvec([0.1, 2.0, -0.3]).as_matrix(), np.ones(3))
    out = tmp_path / "model"
    out.mkdir()
    write_tum(out / "trajectory.txt", est)
    result, _ = evaluate_run(out, KITTI_GT)
    assert result.matched == 160
    assert result.path_length == pytest.approx(90.6, abs=0.1)
    assert result.scale == pytest.approx(50.0, rel=4.4e-10)  # measured 2.9e-10 off
    assert result.ate_rmse < 3.4e-7  # measured 2.2e-7: limited by the 9 significant digits of the file


def test_cross_check_with_evo(tmp_path: Path) -> None:
    pytest.importorskip("evo", reason="evo not installed (optional cross-check)")
    from evo.core import metrics as evo_metrics
    from evo.core import sync
    from evo.tools import file_interface

    ref = curve(80)
    rng = np.random.default_rng(5)
    est = transformed(ref, 0.5, Rotation.from_rotvec([0.2, 0.1, 1.0]).as_matrix(), np.ones(3))
    est.poses[:, :3] += 0.05 * rng.normal(size=(80, 3))
    write_tum(tmp_path / "est.txt", est)
    write_tum(tmp_path / "ref.txt", ref)
    ours = evaluate(read_tum(tmp_path / "est.txt"), read_tum(tmp_path / "ref.txt"), align="sim3")
    traj_ref = file_interface.read_tum_trajectory_file(str(tmp_path / "ref.txt"))
    traj_est = file_interface.read_tum_trajectory_file(str(tmp_path / "est.txt"))
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=0.02)
    traj_est.align(traj_ref, correct_scale=True)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    evo_rmse = ape.get_statistic(evo_metrics.StatisticsType.rmse)
    assert ours.ate_rmse == pytest.approx(evo_rmse, rel=1e-12)  # measured 8.3e-16 rel, float rounding

