"""Fast smoke tests of the benchmark: ``benchmarks/run.py`` on a few frames of examples/room
(table, header, failed runs as rows, ratio columns) and ``benchmarks/colmap_sfm.py`` SfM on
8 frames of it (seconds at 320x240)."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from lgu_recon.eval.colmap import image_timestamps, read_colmap_trajectory
from lgu_recon.eval.metrics import evaluate
from lgu_recon.io.trajectory import read_tum
from helpers.limits import HANG_TIMEOUT_S  # the benchmark children below take 20-60 s idle

ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "benchmarks" / "run.py"
EXAMPLE = ROOT / "examples" / "room"

sys.path.insert(0, str(ROOT / "benchmarks"))
import colmap_sfm  # noqa: E402


def run_benchmark(tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess, str]:
    table = tmp_path / "results.md"
    proc = subprocess.run(
        [sys.executable, str(RUN), *args, "--out", str(tmp_path / "runs"), "--table", str(table)],
        capture_output=True, text=True, timeout=HANG_TIMEOUT_S, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert table.is_file(), proc.stdout
    return proc, table.read_text()


def table_rows(text: str) -> dict[str, dict[str, str]]:
    """Markdown table rows by method: ``{method: {column: cell}}`` (all tables of the file)."""
    rows, header = {}, None
    for line in text.splitlines():
        if not line.startswith("|"):
            header = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            header = cells
        elif not set(line) <= set("|- "):
            rows[cells[0]] = dict(zip(header, cells))
    return rows


def test_room_table_has_finite_ate(tmp_path):
    proc, text = run_benchmark(tmp_path, str(EXAMPLE), "--end", "12", "--skip-colmap",
                               "--lgu-modes", "mono")
    lines = text.splitlines()
    machine = next(line for line in lines if line.startswith("Machine:"))
    assert "CPUs" in machine and "torch" in machine and "pycolmap" in machine
    assert "## room" in text
    rows = table_rows(text)
    row = rows["lgu-recon classical mono"]
    ate = float(row["ATE RMSE m"])
    assert math.isfinite(ate) and 0 <= ate < 0.0006, row  # m; measured 0.0004 (0.0015 unrefined)
    # the sparse model's figures, measured on the model file: 0.091 px, 7.88 views, 1680
    assert float(row["reproj px"]) < 0.136 and float(row["track len"]) > 5.3, row
    assert int(row["min obs"]) > 1120, row
    assert row["registered"] == "12/12"
    assert float(row["wall s"]) > 0 and float(row["peak RSS MB"]) > 0
    assert row["ATE/path"].endswith("%")
    # the synthetic room's notes: the all-frame path over the true one, the mesh against the room
    path = float(row["notes"].split("path ", 1)[1].split(" of the true", 1)[0])
    assert abs(path - 1) < 0.0006, row["notes"]  # measured 1.0004
    mesh_mm = float(row["notes"].split("mesh median ", 1)[1].split(" mm", 1)[0])
    assert 0 < mesh_mm < 30.6, row["notes"]  # measured 20.4 mm (monocular depth, 12 frames)
    assert not any(method.startswith("colmap") for method in rows)
    assert "room" in proc.stdout  # the table is printed as well


def test_failed_run_is_a_row_and_the_benchmark_goes_on(tmp_path):
    broken = tmp_path / "broken"
    (broken / "rgb").mkdir(parents=True)
    (broken / "rgb.txt").write_text("0.0 rgb/missing.png\n")
    (broken / "calib.txt").write_text("100 100 50 50\n")
    _, text = run_benchmark(tmp_path, str(broken), str(tmp_path / "absent"), "--skip-colmap")
    rows = table_rows(text)
    notes = rows["lgu-recon classical mono"]["notes"]
    assert "FAILED: exit 2" in notes and "missing.png" in notes, notes
    assert rows["lgu-recon classical mono"]["ATE RMSE m"] == "n/a"
    assert "## absent" in text and "not found" in text


def test_colmap_rows_and_ratios(tmp_path):
    _, text = run_benchmark(tmp_path, str(EXAMPLE), "--end", "30", "--stride", "4", "--skip-lgu")
    rows = table_rows(text)
    assert set(rows) == {"colmap incremental", "colmap global", "colmap incremental, focal unknown",
                         "colmap global, focal unknown"}  # the example has a calib.txt
    for row in rows.values():
        assert row["registered"] == "8/8", row
        assert float(row["ATE RMSE m"]) < 0.0015  # measured 0.0009 (incremental), 0.0010 (global)
    # COLMAP's own focal, from its prior 384 px (true 277.13); % bounds, measured +0.05, +0.35
    for mapper, bound in (("incremental", 0.08), ("global", 0.53)):
        notes = rows[f"colmap {mapper}, focal unknown"]["notes"]
        error = float(notes.split("focal ", 1)[1].split("(", 1)[1].split(" %", 1)[0])
        assert abs(error) < bound, notes
    ref = rows["colmap incremental"]
    assert ref["time x colmap incremental"] == "1.00" and ref["ATE x colmap incremental"] == "1.00"
    assert float(rows["colmap global"]["time x colmap incremental"]) > 0


def test_table_ratios_and_failed_reference():
    import run as bench

    def make(method, wall, ate, error=None):
        r = bench.Run(method, [], Path("x"), "colmap" if method.startswith("colmap") else "lgu")
        r.wall_s, r.peak_rss_mb, r.registered, r.total = wall, 100.0, 5, 6
        r.ate_rmse, r.ate_over_path, r.error = ate, ate / 10.0, error
        r.worst_over_path = ate / 5.0
        return r

    runs = [make("lgu-recon classical mono", 30.0, 0.5), make("colmap incremental", 10.0, 0.25),
            make("colmap global", 5.0, float("nan"), error="exit 1: boom | bang")]
    rows = table_rows(bench.table(Path("/d/seq"), runs))
    lgu = rows["lgu-recon classical mono"]
    assert lgu["time x colmap incremental"] == "3.00" and lgu["ATE x colmap incremental"] == "2.00"
    assert lgu["registered"] == "5/6" and lgu["ATE/path"] == "5.00 %"
    assert lgu["worst/path"] == "10.00 %"
    failed = rows["colmap global"]
    assert failed["ATE RMSE m"] == "n/a" and failed["ATE x colmap incremental"] == "n/a"
    assert "FAILED: exit 1: boom / bang" in failed["notes"]
    runs[1].error = "exit 1: nothing"  # no usable reference: every ratio is n/a
    rows = table_rows(bench.table(Path("/d/seq"), runs))
    assert rows["lgu-recon classical mono"]["time x colmap incremental"] == "n/a"


@pytest.mark.parametrize("mapper", colmap_sfm.MAPPERS)
def test_colmap_sfm_registers_room_frames(tmp_path, mapper):
    out = tmp_path / mapper
    res = colmap_sfm.run_sfm(EXAMPLE, out, mapper, end=30, stride=4)
    assert res.total == 8
    assert res.registered >= 6, res  # measured 8
    model = Path(res.model)
    assert model == out / "sparse" and (model / "images.bin").is_file()
    rec = pycolmap.Reconstruction(str(model))
    (camera,) = rec.cameras.values()
    assert camera.model.name == "PINHOLE"
    want = [float(v) for v in (EXAMPLE / "calib.txt").read_text().split()[:4]]
    np.testing.assert_allclose(camera.params, want)  # known intrinsics, never refined
    est = read_colmap_trajectory(model, image_timestamps(EXAMPLE))
    result = evaluate(est, read_tum(EXAMPLE / "groundtruth.txt"), align="sim3")
    assert result.matched == res.registered
    assert result.ate_rmse < 0.0015, result.ate_rmse  # m; measured 0.00092, 0.00100


def test_colmap_sfm_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    code = colmap_sfm.main([str(EXAMPLE), str(out), "--end", "30", "--stride", "4"])
    assert code == 0
    assert "registered 8/8 images" in capsys.readouterr().out
    assert (out / "sfm.json").is_file()
    assert colmap_sfm.main([str(EXAMPLE), str(out), "--end", "30", "--stride", "4"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert colmap_sfm.main([str(tmp_path / "nothing"), str(tmp_path / "o2")]) == 2
    assert "not found" in capsys.readouterr().err


def test_reference_ops_rows_run_the_torch_ops(tmp_path):
    import run as bench

    args = bench.parse_args([str(EXAMPLE), "--skip-colmap", "--lgu-modes", "mono", "--reference-ops"])
    runs = bench.plan(EXAMPLE, tmp_path, args, ("classical",))
    by_method = {r.method: r for r in runs}
    ref = by_method["lgu-recon classical mono, trajectory only, torch reference ops"]
    assert ref.env == {"LGU_RECON_EXT": "0"} and "--no-maps" in ref.command
    assert ref.out != by_method["lgu-recon classical mono, trajectory only"].out
    assert all(r.env == {} for r in runs if r is not ref)


def test_mesh_alignment_fixes_the_roll_about_a_straight_path():
    """A straight 1 m walk seen from a world turned by 0.2 rad, its centres 2 mm noisy: the
    centres alone leave the roll about the path to the noise, the whole poses recover it."""
    import run as bench
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    n = 30
    T_gt = np.repeat(np.eye(4)[None], n, 0)
    T_gt[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, (n, 3))).as_matrix()
    T_gt[:, 0, 3] = np.linspace(0, 1, n)  # along x
    G = np.eye(4)
    G[:3, :3] = Rotation.from_rotvec([0.2, -0.1, 0.05]).as_matrix()
    G[:3, 3] = [0.3, 0.1, -0.2]
    T_est = np.linalg.inv(G) @ T_gt
    T_est[:, :3, 3] += rng.normal(0, 0.002, (n, 3))

    def rotation_error(R):
        return np.linalg.norm(Rotation.from_matrix(R.T @ G[:3, :3]).as_rotvec())

    _, R_centres, _ = bench.umeyama(T_est[:, :3, 3], T_gt[:, :3, 3], with_scale=False)
    s, R_poses, _ = bench.pose_alignment(T_est, T_gt, 4.0, with_scale=False)
    assert rotation_error(R_poses) < 2.8e-5  # rad; measured 1.8e-5
    assert rotation_error(R_centres) > 0.1  # measured 1.21: any roll fits a straight line
    assert s == 1.0


def test_rendered_rooms_and_uncalibrated_rows_are_planned(tmp_path):
    import run as bench

    assert bench.parse_args([]).rendered_fovs == [50.0, 70.0, 90.0]  # issue 16's three rooms
    assert bench.parse_args([]).rendered_k1 == [-0.15]  # and one through a lens
    assert bench.parse_args([str(EXAMPLE)]).rendered_fovs == []
    assert bench.parse_args([str(EXAMPLE)]).rendered_k1 == []
    assert bench.parse_args([str(EXAMPLE), "--rendered-fovs", "75"]).rendered_fovs == [75.0]
    with pytest.raises(SystemExit):
        bench.parse_args(["--rendered-fovs", "wide"])
    args = bench.parse_args([str(EXAMPLE), "--lgu-modes", "mono", "--colmap-mappers", "incremental"])
    runs = {r.method: r for r in bench.plan(EXAMPLE, tmp_path, args, ("classical",))}
    withheld = runs["lgu-recon classical mono, calibration withheld"]
    source = Path(withheld.command[withheld.command.index("run") + 1])
    assert not (source / "calib.txt").exists() and (source / "groundtruth.txt").is_file()
    assert "--unknown-focal" in runs["colmap incremental, focal unknown"].command
    assert "--unknown-focal" not in runs["colmap incremental"].command


def test_long_sequence_table(tmp_path):
    """benchmarks/long_sequence.py renders the room once and prints a row per frame count, each
    relative to the shortest run."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "long_sequence.py"), "--frames", "12,24",
         "--colmap-frames", "0", "--out", str(tmp_path), "--table", str(tmp_path / "long.md")],
        capture_output=True, text=True, timeout=HANG_TIMEOUT_S, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "room_24_240x320" / "groundtruth.txt").is_file()
    lines = [line for line in proc.stdout.splitlines() if line.startswith("| lgu-recon")]
    assert len(lines) == 2, proc.stdout
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    assert [c[1] for c in cells] == ["12", "24"]
    assert cells[0][5] == "1.00" and cells[0][6] == "1.00"
    assert float(cells[1][5]) > 0 and float(cells[1][4]) > 0
    for c in cells:
        assert 0 <= float(c[7]) < 0.0029, c  # m; measured 0.0016 and 0.0019
    assert lines[0] in (tmp_path / "long.md").read_text()
