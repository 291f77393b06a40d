"""``lgu-recon batch``: manifests (YAML, CSV, folder), failures kept to their sequence, resume
after a kill, same results with more workers, every manifest error at once, the Ray backend.

The sequences are tiny (12 frames of 160x120, trajectory only, few BA iterations), so that each
child run costs about as much as importing torch."""

import csv
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from click.testing import CliRunner

from lgu_recon.batch.manifest import BatchDefaults, ManifestError, load_manifest, parse_pairs
from lgu_recon.cli import main
from lgu_recon.io.trajectory import read_tum
from lgu_recon.synthetic import render_sequence, write_tum_folder
from helpers.limits import HANG_TIMEOUT_S  # each batch child here runs seconds

SMALL = """\
tracking: {filter_thresh: 0.5, warmup: 4, init_iters: 2, iters1: 1, iters2: 1}
backend: {enabled: false}
filler: {iters: 2}
output: {plots: false}
matcher: {classical: {preset: ultrafast}}
"""


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two good TUM-style sequences (seeds 0 and 1), a corrupt one, and the small settings."""
    root = tmp_path_factory.mktemp("batch-data")
    for name, seed in (("a", 0), ("c", 1)):
        write_tum_folder(render_sequence(12, (120, 160), seed=seed, supersample=1), root / name,
                         depth=False)
    shutil.copytree(root / "a", root / "b")
    (root / "b" / "rgb" / "000003.png").write_bytes(b"not a png")
    (root / "small.yaml").write_text(SMALL)
    return root


def batch_args(manifest, out, data, *extra):
    return ["batch", str(manifest), "--out", str(out), "--config", str(data / "small.yaml"),
            "--no-maps", "--quiet", *map(str, extra)]


def test_children_run_the_checkout_under_test(tmp_path):
    """A child started away from the repository imports this checkout's lgu_recon (see
    conftest.py), not another one installed in the environment."""
    import lgu_recon

    child = subprocess.run([sys.executable, "-c", "import lgu_recon; print(lgu_recon.__file__)"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=HANG_TIMEOUT_S)
    assert child.returncode == 0, child.stderr
    assert os.path.samefile(child.stdout.strip(), lgu_recon.__file__)


def run_batch(*args, cwd):
    """``python -m lgu_recon.cli batch ...`` in a subprocess, as a user would run it."""
    return subprocess.run([sys.executable, "-m", "lgu_recon.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=HANG_TIMEOUT_S)


def invoke(*args):
    """The batch command in this process (saves a torch import; the sequences still get theirs)."""
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def summary(out):
    with (out / "summary.csv").open(newline="") as f:
        return {row["name"]: row for row in csv.DictReader(f)}


def status(out, name):
    path = out / ".status" / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def test_corrupt_sequence_fails_alone(data, tmp_path):
    folder = tmp_path / "seqs"  # the folder form: every subfolder a sequence
    for name in "abc":
        shutil.copytree(data / name, folder / name)
    out = tmp_path / "out"
    r = invoke(*batch_args(folder, out, data, "--workers", 2))
    assert r.exit_code == 1, r.output
    rows = summary(out)
    assert [rows[n]["state"] for n in "abc"] == ["done", "failed", "done"]
    assert "cannot decode image" in rows["b"]["reason"] and "000003.png" in rows["b"]["reason"]
    assert "\n" not in rows["b"]["reason"]
    for n in "ac":
        assert rows[n]["frames"] == "12" and int(rows[n]["keyframes"]) >= 2
        assert 0 <= float(rows[n]["ate_rmse"]) < 0.05 and rows[n]["ate_align"] == "sim3"
        assert (out / n / "report.json").is_file() and status(out, n)["state"] == "done"
    assert status(out, "b")["state"] == "failed" and status(out, "b")["exit_code"] == 2
    assert "error: cannot decode image" in (out / "logs" / "b.log").read_text()
    assert not (out / "b").exists()


def test_killed_batch_resumes(data, tmp_path):
    manifest = tmp_path / "batch.yaml"  # the YAML form, paths relative to the manifest
    shutil.copytree(data / "a", tmp_path / "in" / "a")
    shutil.copytree(data / "c", tmp_path / "in" / "c")
    manifest.write_text("sequences:\n  - in/a\n  - {input: in/c, name: second}\n")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "lgu_recon.cli", *batch_args(manifest, out, data)]
    proc = subprocess.Popen(cmd, cwd=tmp_path, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + HANG_TIMEOUT_S
    while not ((status(out, "second") or {}).get("pid")):
        assert proc.poll() is None and time.monotonic() < deadline, "second sequence never started"
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert status(out, "a")["state"] == "done"
    assert status(out, "second")["state"] == "running"  # killed: never reported as done
    assert not (out / "second" / "report.json").exists() and not (out / "summary.csv").exists()

    r = invoke(*batch_args(manifest, out, data))
    assert r.exit_code == 0, r.output
    rows = summary(out)
    assert [rows[n]["state"] for n in ("a", "second")] == ["skipped", "done"]
    assert status(out, "second")["state"] == "done" and (out / "second" / "report.json").is_file()
    assert not list(out.glob(".second.*")), "temp folders of the killed run are left"


def test_a_final_record_is_written_before_the_worker_takes_its_next_job(tmp_path, monkeypatch):
    """What the resumed batch above relies on: killed while a later sequence runs, an earlier
    one never still says ``running``, whichever thread reports it."""
    from lgu_recon.batch import jobs
    from lgu_recon.batch.runner import run_local

    layout = jobs.Layout(tmp_path)
    todo = [jobs.Job(name=n, input=tmp_path / n, out=layout.out(n), args=(), log=layout.log(n),
                     status=layout.status(n), groundtruth=None, fingerprint="f", threads=1,
                     timeout=None) for n in ("first", "second")]
    seen = {}

    def child(command, job, env, children, record):  # no process: exit code 2 at once
        seen[job.name] = {j.name: status(tmp_path, j.name)["state"] for j in todo if j is not job
                          and layout.status(j.name).exists()}
        return 2, False, 1

    monkeypatch.setattr(jobs, "_run_child", child)
    reported = []
    run_local(todo, [None], lambda r: reported.append((r.name, status(tmp_path, r.name)["state"])))
    assert seen == {"first": {}, "second": {"first": "failed"}}
    assert reported == [("first", "failed"), ("second", "failed")]


def test_two_workers_same_outputs(data, tmp_path):
    manifest = tmp_path / "batch.csv"  # the CSV form, with key.sub=value overrides
    manifest.write_text(f"input,name,overrides\n{data / 'a'},a,tracking.warmup=4\n"
                        f"{data / 'c'},c,\"input.image_size=[120,160]; tracking.iters1=1\"\n")
    out = tmp_path / "out"
    r = invoke(*batch_args(manifest, out, data, "--workers", 1))
    assert r.exit_code == 0, r.output
    one = {n: read_tum(out / n / "trajectory.txt") for n in "ac"}
    r = invoke(*batch_args(manifest, out, data, "--workers", 2, "--force"))
    assert r.exit_code == 0, r.output
    assert {row["state"] for row in summary(out).values()} == {"done"}  # --force redid both
    for name in "ac":
        two = read_tum(out / name / "trajectory.txt")
        assert np.array_equal(one[name].timestamps, two.timestamps)
        assert np.allclose(one[name].poses, two.poses, atol=1e-6, rtol=0)


def test_manifest_errors_reported_at_once(data, tmp_path):
    (tmp_path / "a").symlink_to(data / "a")
    manifest = tmp_path / "bad.yaml"
    manifest.write_text(
        "- a\n"
        "- missing\n"
        "- {input: a, name: a}\n"
        "- {input: a, name: p, pipeline: nosuch}\n"
        "- {input: a, name: o, overrides: {tracking: {warmpu: 3}, device: 7}}\n"
        "- {input: a, name: k, colour: red}\n")
    out = tmp_path / "out"
    r = invoke(*batch_args(manifest, out, data))
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    expected = ["entry 2 (missing): input not found", "entry 3 (a): duplicate output name 'a'",
                "entry 4 (p): unknown pipeline preset 'nosuch'",
                "entry 5 (o): overrides: tracking.warmpu: unknown setting",
                "entry 5 (o): overrides: device: expected str", "entry 6: unknown key colour"]
    assert len(lines) == len(expected)
    for line, want in zip(lines, expected):
        assert line.startswith(f"error: {manifest}: ") and want in line, line
    assert not out.exists()  # nothing ran, nothing was written

    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("input,name,pipeline,overrides\na,x,kitti,\nmissing,y,,\na,x,,tracking.x=1\n")
    r = invoke(*batch_args(bad_csv, out, data))
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 3 and "line 3 (y): input not found" in lines[0]
    assert "line 4 (x): duplicate output name" in lines[1] and "tracking.x: unknown" in lines[2]


def test_manifest_forms(data, tmp_path):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "batch.yaml").write_text(
        "defaults: {pipeline: tum-rgbd, overrides: {tracking: {warmup: 5}}}\n"
        f"sequences:\n  - ../seqs/a\n  - {{input: {data / 'c'}, name: cc, pipeline: kitti,\n"
        "      overrides: {tracking: {iters1: 2}, matcher: {weights: w.pth}}}\n")
    shutil.copytree(data / "a", tmp_path / "seqs" / "a")
    a, c = load_manifest(tmp_path / "m" / "batch.yaml")
    assert (a.name, a.input, a.pipeline) == ("a", tmp_path / "seqs" / "a", "tum-rgbd")
    assert a.overrides == {"tracking": {"warmup": 5}}
    assert (c.name, c.pipeline) == ("cc", "kitti")
    assert c.overrides == {"tracking": {"warmup": 5, "iters1": 2},
                           "matcher": {"weights": str(tmp_path / "m" / "w.pth")}}

    assert parse_pairs("tracking.warmup=4; input.image_size=[120,160] backend.enabled=false") == {
        "tracking": {"warmup": 4}, "input": {"image_size": [120, 160]}, "backend": {"enabled": False}}
    (tmp_path / "b.csv").write_text("# comment\ninput,depth,pipeline\nseqs/a,seqs/a,kitti\n\n")
    (entry,) = load_manifest(tmp_path / "b.csv")
    assert (entry.name, entry.depth, entry.pipeline) == ("a", tmp_path / "seqs" / "a", "kitti")

    (tmp_path / "seqs" / ".hidden").mkdir()
    (tmp_path / "seqs" / "out").mkdir()
    entries = load_manifest(tmp_path / "seqs", BatchDefaults(pipeline="kitti"),
                            exclude=((tmp_path / "seqs" / "out").resolve(),))
    assert [(e.name, e.pipeline) for e in entries] == [("a", "kitti")]
    (tmp_path / "b.txt").write_text("")
    with pytest.raises(ManifestError, match="unknown manifest type .txt"):
        load_manifest(tmp_path / "b.txt")


def test_output_folder_guards(data, tmp_path):
    folder = tmp_path / "seqs"
    shutil.copytree(data / "a", folder / "a")
    out = tmp_path / "out"
    (out / "a").mkdir(parents=True)  # not written by a batch: never overwritten
    r = invoke(*batch_args(folder, out, data))
    assert r.exit_code == 2 and "was not written by a batch" in r.output
    r = invoke(*batch_args(folder, folder / "a" / "..", data))
    assert r.exit_code == 2 and "would replace the input" in r.output
    (out / "a").rmdir()
    (out / ".status").mkdir()
    with (out / ".status" / "batch.lock").open("a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        r = invoke(*batch_args(folder, out, data))
    assert r.exit_code == 2 and "in use by another lgu-recon batch" in r.output


def test_crashed_child_is_a_failed_row(data, tmp_path):
    shutil.copytree(data / "a", tmp_path / "seqs" / "a")
    out = tmp_path / "out"

    def kill_child():  # what the kernel's OOM killer would do to the sequence's process
        deadline = time.monotonic() + HANG_TIMEOUT_S
        while time.monotonic() < deadline and not (status(out, "a") or {}).get("pid"):
            time.sleep(0.01)
        os.kill(status(out, "a")["pid"], signal.SIGKILL)

    killer = threading.Thread(target=kill_child)
    killer.start()
    r = invoke(*batch_args(tmp_path / "seqs", out, data))
    killer.join()
    assert r.exit_code == 1
    row = summary(out)["a"]
    assert row["state"] == "failed" and row["reason"] == "killed by SIGKILL (out of memory?)"


def test_gpus_give_each_child_its_device(data, tmp_path):
    shutil.copytree(data / "a", tmp_path / "seqs" / "a")
    out = tmp_path / "out"
    r = invoke(*batch_args(tmp_path / "seqs", out, data, "--gpus", "1"))
    header = (out / "logs" / "a.log").read_text().splitlines()[0]
    assert "CUDA_VISIBLE_DEVICES=1 " in header and header.endswith("--device cuda:0")
    row = summary(out)["a"]
    assert (r.exit_code, row["state"]) in ((0, "done"), (1, "failed"))  # failed: no CUDA here
    assert "\n" not in row["reason"]


def test_ray_local_instance(data, tmp_path):
    pytest.importorskip("ray")
    manifest = tmp_path / "batch.yaml"
    manifest.write_text(f"- {data / 'a'}\n- {data / 'b'}\n")
    out = tmp_path / "out"
    r = run_batch(*batch_args(manifest, out, data, "--ray", "local", "--workers", 2), cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    rows = summary(out)
    assert rows["a"]["state"] == "done" and float(rows["a"]["ate_rmse"]) < 0.05
    assert rows["b"]["state"] == "failed" and "cannot decode image" in rows["b"]["reason"]
    assert status(out, "a")["state"] == "done"


def test_ray_missing_is_one_line(monkeypatch):
    from lgu_recon.batch.ray_backend import TaskResources, run_ray
    from lgu_recon.errors import InputError

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(InputError, match=r"--ray needs Ray: pip install 'lgu-recon\[ray\]'"):
        run_ray([], "local", TaskResources(), lambda record: None)
