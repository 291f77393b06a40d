"""Evaluate a reconstruction output folder against ground truth and summarise the result."""

from __future__ import annotations

import json
import math
from pathlib import Path

from lgu_recon.eval.colmap import read_colmap_trajectory
from lgu_recon.eval.metrics import EvalResult, evaluate
from lgu_recon.eval.plots import plot_eval
from lgu_recon.io.atomic import write_text_atomic
from lgu_recon.io.trajectory import read_tum


def evaluate_run(
    out_dir: Path, gt_path: Path, align: str = "sim3", max_diff: float = 0.02,
    colmap: tuple[Path, dict[str, float]] | None = None,
) -> tuple[EvalResult, EvalResult | None]:
    """Score ``out_dir/trajectory.txt`` (and optionally a COLMAP model) against ``gt_path``.

    ``colmap`` is ``(model_dir, image name -> timestamp)``; its registered images are judged
    with the same metric.  Writes ``out_dir/eval.json`` (the scalars of
    :meth:`EvalResult.to_dict`, atomically, with the model's under ``"colmap"``) and
    ``out_dir/eval.png`` (:func:`plot_eval`).

    Raises:
        InputError: a trajectory file or model is missing or malformed, or too few poses match.
    """
    out_dir, gt_path = Path(out_dir), Path(gt_path)
    est_path = out_dir / "trajectory.txt"
    est, ref = read_tum(est_path), read_tum(gt_path)
    result = evaluate(
        est, ref, align=align, max_diff=max_diff, est_name=str(est_path), ref_name=str(gt_path)
    )
    summary = result.to_dict()
    model_result = None
    if colmap is not None:
        model_dir, names = colmap
        model_result = evaluate(read_colmap_trajectory(model_dir, names), ref, align=align,
                                max_diff=max_diff, est_name=str(model_dir), ref_name=str(gt_path))
        summary["colmap"] = model_result.to_dict()
    write_text_atomic(out_dir / "eval.json", json.dumps(summary, indent=2) + "\n")
    plot_eval(out_dir / "eval.png", result, ref)
    return result, model_result


def _num(value: float, fmt: str, unit: str = "") -> str:
    """``value`` formatted with ``fmt`` plus ``unit``, or ``n/a`` when it is not finite."""
    return f"{value:{fmt}}{unit}" if math.isfinite(value) else "n/a"


def format_table(result: EvalResult) -> str:
    """A two-column markdown table of the evaluation, readable as plain text in a terminal."""
    r = result
    rows = [
        ("metric", "value"),
        ("matched poses", f"{r.matched} (estimate {r.n_est}, ground truth {r.n_ref}, "
                          f"max diff {r.max_diff:g} s)"),
        ("alignment", f"{r.align}, scale {r.scale:.4f}"),
        ("path length (GT)", _num(r.path_length, ".2f", " m")),
        ("ATE RMSE", _num(r.ate_rmse, ".4f", " m")),
        ("ATE mean / median", f"{_num(r.ate_mean, '.4f')} / {_num(r.ate_median, '.4f', ' m')}"),
        ("ATE max / std", f"{_num(r.ate_max, '.4f')} / {_num(r.ate_std, '.4f', ' m')}"),
        ("ATE RMSE / path", _num(100.0 * r.ate_over_path, ".2f", " %")),
        ("RPE trans / frame", _num(r.rpe_trans_per_frame, ".4f", " m")),
        ("RPE rot / frame", _num(r.rpe_rot_deg_per_frame, ".3f", " deg")),
        (f"drift ({r.metre_step:g} m segments)", _num(100.0 * r.rpe_per_metre, ".2f", " %")),
    ]
    w_name = max(len(name) for name, _ in rows)
    w_value = max(len(value) for _, value in rows)
    lines = [f"| {name:<{w_name}} | {value:<{w_value}} |" for name, value in rows]
    lines.insert(1, f"|{'-' * (w_name + 2)}|{'-' * (w_value + 2)}|")
    return "\n".join(lines)
