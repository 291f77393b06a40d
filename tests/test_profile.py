"""Stage profile: times and frames add up over repeated stages, and the sampled peak memory sees
an allocation the stage makes and frees."""

import time

import numpy as np

from lgu_recon.eval.profile import StageMeter, rss_mb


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
    before = rss_mb()
    assert before is not None  # Linux: /proc/self/statm
    meter = StageMeter(interval=0.005)
    with meter.stage("maps"):
        block = np.ones(200 * 2**20 // 8)  # 200 MB, touched
        time.sleep(0.1)  # held for 20 sampling intervals
        del block
    assert rss_mb() < before + 100  # freed again
    assert meter.to_dict()["maps"]["peak_rss_mb"] > before + 190
    assert meter.peak_rss_mb() == meter.records["maps"].peak_rss_mb  # the only stage
