"""NetworkMatcher on a tiny keyframe buffer: contract shapes, per-edge state, motion filter."""

import pytest
import torch

from lgu_recon.errors import InputError
from lgu_recon.geometry import se3
from lgu_recon.config.options import NetworkMatcherOptions
from lgu_recon.matchers.network import NetworkMatcher, load_network_matcher, on_the_fly_bytes, volume_bytes
from lgu_recon.model.network import build_network
from lgu_recon.config.model import NetworkOptions
from lgu_recon.slam.buffer import KeyframeBuffer
from lgu_recon.slam.graph import FactorGraph

H, W = 64, 96
INTR = torch.tensor([80.0, 80.0, 47.5, 31.5])


def images(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.randint(0, 256, (3, H, W + 4 * n), generator=g, dtype=torch.uint8)
    return [base[:, :, 4 * k:4 * k + W].contiguous() for k in range(n)]  # a panning camera


def fill_buffer(matcher, n=3):
    buf = KeyframeBuffer(8, (H, W), INTR, matcher.grid)
    for k, img in enumerate(images(n)):
        slot = buf.append(10 + k, float(k), matcher.features(img))
        buf.poses[slot] = se3.exp(torch.tensor([-0.05 * k, 0, 0, 0, 0, 0.0]))
    return buf


@pytest.fixture(scope="module", params=["droid", "lgu"])
def network(request):
    torch.manual_seed(0)
    return build_network(NetworkOptions(variant=request.param))


def test_match_contract_and_state(network):
    matcher = NetworkMatcher(network)
    assert matcher.name == network.variant
    buf = fill_buffer(matcher)
    ii, jj = torch.tensor([0, 1, 1, 2]), torch.tensor([1, 0, 2, 1])
    coords = buf.reproject(ii, jj).coords
    out = matcher.match(buf, ii, jj, coords)
    h, w = H // 8, W // 8
    assert out.targets.shape == out.weights.shape == (4, h, w, 2)
    assert out.damping.shape == (4, h, w)
    for t in (out.targets, out.weights, out.damping):
        assert torch.isfinite(t).all() and t.dtype == coords.dtype
    assert ((out.weights > 0) & (out.weights < 1)).all() and (out.damping > 0).all()
    assert torch.equal(out.damping[1], out.damping[2])  # eta is per source frame
    assert set(matcher._edges) == {(10, 11), (11, 10), (11, 12), (12, 11)}
    assert matcher.upsample_mask(11).shape == (576, h, w) and matcher.upsample_mask(99) is None
    # a second update continues from the stored hidden state: the answer changes
    again = matcher.match(buf, ii, jj, coords)
    assert not torch.allclose(again.targets, out.targets)
    # removing keyframe 1 keeps the state of the other frames' edges (keyed by frame ids)
    kept = matcher._edges[(10, 11)]
    buf.remove(2)
    matcher.match(buf, torch.tensor([0, 1]), torch.tensor([1, 0]), buf.reproject(torch.tensor([0, 1]),
                                                                                   torch.tensor([1, 0])).coords)
    assert set(matcher._edges) == {(10, 11), (11, 10)} and matcher._edges[(10, 11)] is kept


def test_motion_filter_value(network):
    matcher = NetworkMatcher(network)
    a, b = images(2)
    fa, fb = matcher.features(a), matcher.features(b)
    m, state = matcher.motion(fa, fb)
    assert state is None  # DROID's filter carries nothing from frame to frame
    assert isinstance(m, float) and m >= 0 and m == m
    assert "net" in fa and "net" not in fb  # the context encoder ran for the reference only


def test_on_the_fly_droid_equals_volume():
    torch.manual_seed(1)
    net = build_network(NetworkOptions(variant="droid"))
    vol = NetworkMatcher(net, NetworkMatcherOptions(corr_impl="volume"))
    otf = NetworkMatcher(net, NetworkMatcherOptions(corr_impl="on_the_fly"))
    auto = NetworkMatcher(net, NetworkMatcherOptions(corr_impl="auto", volume_budget_mb=1e-3))
    buf = fill_buffer(vol)
    ii, jj = torch.tensor([0, 2]), torch.tensor([2, 0])
    coords = buf.reproject(ii, jj).coords
    a = vol.match(buf, ii, jj, coords)
    b = otf.match(buf, ii, jj, coords)
    c = auto.match(buf, ii, jj, coords)
    assert all(e.corr.on_the_fly for e in auto._edges.values())
    for x, y in ((a, b), (a, c)):
        # measured 9.5e-7 px and 6.0e-8: float32 rounding (summation order)
        assert torch.allclose(x.targets, y.targets, rtol=1e-6, atol=2e-6)
        assert torch.allclose(x.weights, y.weights, rtol=0, atol=1e-6)


def test_factor_graph_update_runs():
    torch.manual_seed(2)
    matcher = NetworkMatcher(build_network(NetworkOptions(variant="lgu")))
    buf = fill_buffer(matcher)
    graph = FactorGraph(buf, matcher)
    graph.add_neighborhood_factors(0, 3, 2)
    graph.update(t0=1, t1=3)
    assert torch.isfinite(buf.poses[:3]).all() and torch.isfinite(buf.disps[:3]).all()


def test_missing_weights_say_where_they_come_from():
    with pytest.raises(InputError) as e:
        load_network_matcher("droid", None)
    msg = str(e.value)
    assert "droid.pth" in msg and "DROID-SLAM repository" in msg and "no LGU-SLAM weights" in msg
    assert "classical" in msg and "\n" not in msg
    with pytest.raises(InputError, match="unknown network matcher"):
        load_network_matcher("raft", None)


def test_update_chunks_fp16_volumes_and_memory_stats(network):
    ii, jj = torch.tensor([0, 1, 1, 2, 2]), torch.tensor([1, 0, 2, 1, 0])
    outs, stats = {}, {}
    for name, opts in {"plain": NetworkMatcherOptions(update_chunk=64),
                       "chunked": NetworkMatcherOptions(update_chunk=2),
                       "fp16": NetworkMatcherOptions(volume_dtype="float16")}.items():
        matcher = NetworkMatcher(network, opts)
        buf = fill_buffer(matcher)
        outs[name] = matcher.match(buf, ii, jj, buf.reproject(ii, jj).coords)
        stats[name] = matcher.stats()
        if name == "fp16":
            levels = next(iter(matcher._edges.values())).corr.levels
            assert all(x.dtype == torch.float16 for x in levels)
        else:
            # the per-edge estimate is what an edge's state really holds
            e = next(iter(matcher._edges.values()))
            assert stats[name]["edge_mb_volume"] == pytest.approx(matcher._edge_bytes(e) / 2 ** 20, abs=1e-3)
    for a, b in zip(outs["plain"].__dict__.values(), outs["chunked"].__dict__.values()):
        # chunking the update does not change it: measured 9.5e-7, float32 rounding
        assert torch.allclose(a, b, rtol=1e-6, atol=2e-6)
    # measured 4.8e-5 px
    assert torch.allclose(outs["fp16"].targets, outs["plain"].targets, rtol=0, atol=7e-5)
    assert stats["plain"]["peak_edges"] == 5 and stats["plain"]["peak_update_edges"] == 5
    assert stats["chunked"]["peak_update_edges"] == 2
    assert stats["fp16"]["volume_dtype"] == "float16" and stats["plain"]["volume_dtype"] == "float32"
    assert stats["fp16"]["peak_edge_state_mb"] < stats["plain"]["peak_edge_state_mb"]
    assert stats["plain"]["edge_mb_on_the_fly"] > 0
    # at 384x512 a volume edge is 47.8 MiB in fp32, the on-the-fly state 3.5 MiB
    assert volume_bytes(48, 64, 4) / 2 ** 20 == pytest.approx(47.81, abs=0.01)
    assert on_the_fly_bytes(48, 64, 4) / 2 ** 20 == pytest.approx(3.49, abs=0.01)
    with pytest.raises(ValueError, match="volume_dtype"):
        NetworkMatcherOptions(volume_dtype="bfloat16")
