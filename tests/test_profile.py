"""Stage profile: times and frames add up over repeated stages, the sampled peak sees memory a
stage frees before it ends, and the real reading sees an allocation."""

import mmap
import threading

import numpy as np

from lgu_recon.eval.profile import StageMeter, rss_mb
from helpers.limits import HANG_TIMEOUT_S


def test_repeated_stage_adds_time_and_frames():
    meter = StageMeter()
    for frames in (3, 4):
        with meter.stage("tracking", frames=frames) as record:
            record.frames += 1
    with meter.stage("writing"):
        pass
    profile = meter.to_dict()
    assert list(profile) == ["tracking", "writing"]
    assert profile["tracking"]["frames"] == 9 and profile["writing"]["frames"] == 0
    assert profile["writing"]["frames_per_second"] is None
    seconds = meter.seconds()["tracking"]
    assert profile["tracking"]["frames_per_second"] == round(9 / seconds, 2)
    assert meter.summary().startswith("profile: tracking ")


def test_peak_sees_memory_freed_before_the_stage_ends():
    """A scripted reading: 900 MB while the stage holds a block, 100 MB before and after; the
    block is freed only once the sampling thread has read it twice."""
    holding, seen = threading.Event(), threading.Event()
    reads = []

    def rss():
        value = 900.0 if holding.is_set() else 100.0
        reads.append(value)
        if reads.count(900.0) >= 2:
            seen.set()
        return value

    meter = StageMeter(interval=0.001, rss=rss)
    with meter.stage("maps"):
        holding.set()
        assert seen.wait(HANG_TIMEOUT_S)
        holding.clear()
    assert reads[0] == reads[-1] == 100.0  # at the start and at the end the block is not held
    assert meter.to_dict()["maps"]["peak_rss_mb"] == 900.0 == meter.peak_rss_mb()


def test_real_reading_sees_an_allocation():
    """200 MB of fresh pages (an anonymous mapping: malloc may hand back memory that is already
    resident, as it did in the full suite), written, alive when the stage ends."""
    before = rss_mb()
    assert before is not None  # Linux: /proc/self/statm
    meter = StageMeter()
    block = mmap.mmap(-1, 200 * 2**20)
    with meter.stage("maps"):
        view = np.frombuffer(block, np.uint8)
        view[:] = 1
    assert meter.records["maps"].peak_rss_mb > before + 190
    del view
    block.close()
