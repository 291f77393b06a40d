"""Time and peak memory of lgu-recon over the length of a sequence (issue 19, item 3).

``python benchmarks/long_sequence.py [--frames 1000,2000,4000] [--size 240x320] [--out DIR]
[--table FILE] [--maps] [--colmap-frames N] [--timeout S]``

Renders the synthetic room's ``walk`` (seed 0, examples/room's camera, with its depth: the
RGB-D case) once at the largest count (the rendering is not timed; kept in ``OUT/room_N`` for
a later run) and, for each count, runs ``lgu-recon`` on its first N frames (``--end N``; the
trajectory only unless ``--maps``) in a child process, timed and its peak RSS taken as
``benchmarks/run.py`` takes them; then COLMAP incremental (``benchmarks/colmap_sfm.py``) on the
first ``--colmap-frames`` (default: the smallest count; 0: none) as the reference row.  Prints
a markdown table: frames, wall seconds, milliseconds per frame, peak RSS, each also over the
shortest lgu-recon run's, and the ATE after Sim(3) alignment; the same into ``--table``
(default ``benchmarks/long_results.md``).  Issue 19's bar: from 1000 to
4000 frames the time grows at most 4.4x and the peak memory at most 1.5x.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import run as bench  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from lgu_recon.eval.metrics import evaluate
from lgu_recon.io.atomic import write_text_atomic
from lgu_recon.io.trajectory import read_tum

DEFAULT_FRAMES = (1000, 2000, 4000)
DEFAULT_TABLE = bench.HERE / "long_results.md"


def render(folder: Path, n_frames: int, size: tuple[int, int]) -> Path:
    """``folder`` holding the room's walk of ``n_frames`` at ``size`` ``(H, W)`` with depth and
    ground truth; rendered only where not already complete (``groundtruth.txt`` is written
    last)."""
    from lgu_recon.synthetic import render_sequence, write_tum_folder

    if not (folder / "groundtruth.txt").is_file():
        print(f"rendering {n_frames} frames at {size[1]}x{size[0]} (not timed) ...", flush=True)
        write_tum_folder(render_sequence(n_frames=n_frames, size=size, path="walk", seed=0), folder)
    return folder


def measure(cmd: list[str], out: Path, dataset: Path, timeout_s: float, kind: str) -> dict:
    """Run ``cmd`` (writing ``out``) and return its wall time, peak RSS and ATE (NaN where the
    run failed, with ``error`` set)."""
    code, wall, rss = bench.run_child(cmd, out.with_name(out.name + ".log"), timeout_s)
    row = {"wall_s": wall, "rss_mb": rss, "ate": math.nan, "error": None}
    if code is None:
        row["error"] = f"timeout after {timeout_s:g} s"
        return row
    if code != 0:
        row["error"] = f"exit {code}"
        return row
    if kind == "lgu":
        est = read_tum(out / "trajectory.txt")
    else:
        from lgu_recon.eval.colmap import image_timestamps, read_colmap_trajectory

        info = json.loads((out / "sfm.json").read_text())
        est = read_colmap_trajectory(Path(info["model"]), image_timestamps(dataset))
    row["ate"] = evaluate(est, read_tum(dataset / "groundtruth.txt"), "sim3").ate_rmse
    return row


def table(rows: list[tuple[str, int, dict]]) -> str:
    base = next((r for m, _, r in rows if m.startswith("lgu-recon") and r["error"] is None), None)
    cols = ["method", "frames", "wall s", "ms/frame", "peak RSS MB", "time x shortest",
            "RSS x shortest", "ATE m"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for method, n, r in rows:
        relative = base is not None and method.startswith("lgu-recon")

        def ratio(key: str) -> str:
            return f"{r[key] / base[key]:.2f}" if relative else "n/a"

        cells = [method, str(n), f"{r['wall_s']:.1f}", f"{1000 * r['wall_s'] / n:.0f}",
                 f"{r['rss_mb']:.0f}", ratio("wall_s"), ratio("rss_mb"),
                 r["error"] or f"{r['ate']:.4f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", default=",".join(str(n) for n in DEFAULT_FRAMES),
                    help="comma-separated frame counts (default %(default)s)")
    ap.add_argument("--size", default="240x320", help="HxW of the rendered frames (default %(default)s)")
    ap.add_argument("--out", type=Path, help="folder for the rendering and the runs (default: a new "
                    "temporary folder)")
    ap.add_argument("--table", type=Path, default=DEFAULT_TABLE,
                    help="markdown file for the table (default: benchmarks/long_results.md)")
    ap.add_argument("--maps", action="store_true", help="full runs (maps and exports), not the "
                    "trajectory only")
    ap.add_argument("--colmap-frames", type=int, default=None,
                    help="frames for the COLMAP row (default: the smallest count; 0: no COLMAP row)")
    ap.add_argument("--timeout", type=float, default=3 * bench.DEFAULT_TIMEOUT_S,
                    help="seconds per run before it is killed (default %(default)g)")
    args = ap.parse_args(argv)
    try:
        args.frames = sorted({int(v) for v in args.frames.split(",") if v.strip()})
        height, width = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        ap.error("--frames takes counts such as 1000,2000 and --size HxW such as 240x320")
    if not args.frames or min(args.frames) < 10 or height < 64 or width < 64:
        ap.error("--frames: at least 10 each; --size: at least 64x64")
    args.size = (height, width)
    if args.colmap_frames is None:
        args.colmap_frames = args.frames[0]
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    out = args.out.resolve() if args.out else Path(tempfile.mkdtemp(prefix="lgu-long-"))
    out.mkdir(parents=True, exist_ok=True)
    largest = max(args.frames + [args.colmap_frames])
    dataset = render(out / f"room_{largest}_{args.size[0]}x{args.size[1]}", largest, args.size)
    rows = []
    for n in args.frames:
        run_out = out / f"lgu_{n}"
        cmd = [sys.executable, "-m", "lgu_recon.cli", "run", str(dataset), "--out", str(run_out),
               "--quiet", "--overwrite", "--end", str(n)] + ([] if args.maps else ["--no-maps"])
        print(f"lgu-recon on {n} frames ...", end=" ", flush=True)
        rows.append(("lgu-recon rgbd" + ("" if args.maps else ", trajectory only"), n,
                     measure(cmd, run_out, dataset, args.timeout, "lgu")))
        print(f"{rows[-1][2]['wall_s']:.1f} s, {rows[-1][2]['rss_mb']:.0f} MB", flush=True)
    if args.colmap_frames:
        n = args.colmap_frames
        run_out = out / f"colmap_{n}"
        cmd = [sys.executable, str(bench.COLMAP_SCRIPT), str(dataset), str(run_out), "--mapper",
               "incremental", "--overwrite", "--end", str(n)]
        print(f"COLMAP incremental on {n} frames ...", end=" ", flush=True)
        rows.append(("colmap incremental", n, measure(cmd, run_out, dataset, args.timeout, "colmap")))
        print(f"{rows[-1][2]['wall_s']:.1f} s", flush=True)
    command = " ".join(sys.argv[1:] if argv is None else argv)
    text = (f"# lgu-recon over the length of a sequence\n\n{bench.machine_line()}\n\n"
            f"Command: `python benchmarks/long_sequence.py {command}`.\n\n{table(rows)}\n")
    print("\n" + text)
    args.table.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.table, text)
    print(f"table written to {args.table}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
