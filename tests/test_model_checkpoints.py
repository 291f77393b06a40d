"""Checkpoint layouts of reference-architecture §1.6, written out key by key, load strictly;
bad files are refused; a droid.pth-initialised LGU network computes exactly what DROID computes."""

import pickle
from dataclasses import replace

import pytest
import torch

from lgu_recon.errors import InputError
from lgu_recon.config.options import NetworkMatcherOptions
from lgu_recon.geometry.projective import coords_grid
from lgu_recon.matchers.network import load_network_matcher
from lgu_recon.model.checkpoints import (describe_checkpoint, detect_layout, load_checkpoint, load_network,
                                         network_from_state_dict, write_options)
from lgu_recon.model.kan import uniform_knots
from lgu_recon.config.model import LGUOptions, NetworkOptions
from lgu_recon.ops.correlation import all_pairs_volume


def encoder_keys(name: str, out_dim: int) -> dict[str, tuple[int, ...]]:
    k = {f"{name}.conv1.weight": (32, 3, 7, 7), f"{name}.conv1.bias": (32,)}
    chans = {1: (32, 32), 2: (32, 64), 3: (64, 128)}
    for layer, (cin, cout) in chans.items():
        for block in (0, 1):
            first_in = cin if block == 0 else cout
            k[f"{name}.layer{layer}.{block}.conv1.weight"] = (cout, first_in, 3, 3)
            k[f"{name}.layer{layer}.{block}.conv1.bias"] = (cout,)
            k[f"{name}.layer{layer}.{block}.conv2.weight"] = (cout, cout, 3, 3)
            k[f"{name}.layer{layer}.{block}.conv2.bias"] = (cout,)
        if layer > 1:
            k[f"{name}.layer{layer}.0.downsample.0.weight"] = (cout, cin, 1, 1)
            k[f"{name}.layer{layer}.0.downsample.0.bias"] = (cout,)
    k[f"{name}.conv2.weight"] = (out_dim, 128, 1, 1)
    k[f"{name}.conv2.bias"] = (out_dim,)
    return k


def update_keys(heads: int, gru: str) -> dict[str, tuple[int, ...]]:
    k = {}

    def conv(name, cout, cin, ks):
        k[f"update.{name}.weight"] = (cout, cin, ks, ks)
        k[f"update.{name}.bias"] = (cout,)

    conv("corr_encoder.0", 128, 196, 1)
    conv("corr_encoder.2", 128, 128, 3)
    conv("flow_encoder.0", 128, 4, 7)
    conv("flow_encoder.2", 64, 128, 3)
    conv("weight.0", 128, 128, 3)
    conv("weight.2", heads, 128, 3)
    conv("delta.0", 128, 128, 3)
    conv("delta.2", heads, 128, 3)
    for g in ("convz", "convr", "convq"):
        conv(f"gru.{g}", 128, 448, 3)
    conv("gru.w", 128, 128, 1)
    if gru == "conv":
        for g in ("convz_glo", "convr_glo", "convq_glo"):
            conv(f"gru.{g}", 128, 128, 1)
    else:
        for g in ("kanz_glo", "kanr_glo", "kanq_glo"):
            k[f"update.gru.{g}.grid"] = (128, 10)
            k[f"update.gru.{g}.base_weight"] = (128, 128)
            k[f"update.gru.{g}.spline_weight"] = (128, 128, 6)
            k[f"update.gru.{g}.spline_scaler"] = (128, 128)
    conv("agg.conv1", 128, 128, 3)
    conv("agg.conv2", 128, 128, 3)
    conv("agg.eta.0", 1, 128, 3)
    conv("agg.upmask.0", 576, 128, 1)
    return k


def lgu_extra_keys() -> dict[str, tuple[int, ...]]:
    return {"GA.meanMap.weight": (2, 16), "GA.meanMap.bias": (2,), "GA.covMap.weight": (2, 16),
            "GA.covMap.bias": (2,), "GA.map.weight": (16, 256), "GA.map.bias": (16,),
            "GA.mapA.0.weight": (16, 256), "GA.mapA.0.bias": (16,),
            "ofsMap.weight": (98, 256, 3, 3), "ofsMap.bias": (98,),
            "ofs_residual.weight": (98, 256, 3, 3), "ofs_residual.bias": (98,)}


def fill(spec: dict[str, tuple[int, ...]], seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for name, shape in spec.items():
        if name.endswith(".grid"):
            out[name] = uniform_knots(shape[0])
        else:
            fan_in = max(1, int(torch.tensor(shape[1:]).prod())) if len(shape) > 1 else 1
            out[name] = torch.randn(shape, generator=g) / fan_in ** 0.5
    return out


def droid_state_dict(seed=0, heads=3):
    spec = {**encoder_keys("fnet", 128), **encoder_keys("cnet", 256), **update_keys(heads, "conv")}
    return {"module." + k: v for k, v in fill(spec, seed).items()}


def lgu_state_dict(seed=0):
    spec = {**encoder_keys("fnet", 128), **encoder_keys("cnet", 256), **lgu_extra_keys(),
            **update_keys(2, "kan")}
    sd = fill(spec, seed)
    sd["GA.mapA.0.weight"], sd["GA.mapA.0.bias"] = sd["GA.map.weight"], sd["GA.map.bias"]
    return sd


def test_layout_sizes_match_reference():
    droid, lgu = droid_state_dict(), lgu_state_dict()
    assert len(droid) == 102 and len(lgu) == 120
    n2 = sum(v[:2].numel() if ".2." in k and ("weight.2" in k or "delta.2" in k) else v.numel()
             for k, v in droid.items())
    assert abs(n2 / 1e6 - 4.00) < 0.01
    assert abs(sum(v.numel() for v in lgu.values()) / 1e6 - 4.80) < 0.02
    assert detect_layout(droid) == "droid" and detect_layout(lgu) == "lgu"
    assert detect_layout({"foo": torch.zeros(1)}) == "unknown"


def test_droid_checkpoint_loads_strictly_with_sliced_heads(tmp_path):
    sd = droid_state_dict()
    path = tmp_path / "droid.pth"
    torch.save(sd, path)
    net = load_network(path, NetworkOptions(variant="droid"))
    own = net.state_dict()
    assert len(own) == 102
    assert torch.equal(own["update.delta.2.weight"], sd["module.update.delta.2.weight"][:2])
    assert torch.equal(own["fnet.layer3.0.downsample.0.weight"], sd["module.fnet.layer3.0.downsample.0.weight"])
    text = describe_checkpoint(path)
    assert "layout:     droid" in text and "3 output rows stored, 2 used" in text
    assert "module. on 102 keys" in text


def test_lgu_checkpoint_loads_strictly(tmp_path):
    sd = lgu_state_dict()
    path = tmp_path / "lgu.pth"
    torch.save(sd, path)
    net = load_network(path, NetworkOptions(variant="lgu"))
    own = net.state_dict()
    assert list(own) == list(dict.fromkeys(own))  # no duplicates; both GA key families present
    assert set(own) == set(sd)
    assert list(dict.fromkeys(k.split(".")[0] for k in own)) == ["fnet", "cnet", "GA", "ofsMap",
                                                                   "ofs_residual", "update"]
    assert torch.equal(own["update.gru.kanq_glo.spline_weight"], sd["update.gru.kanq_glo.spline_weight"])
    assert net.GA.map is net.GA.mapA[0]
    with pytest.raises(InputError, match="LGU-SLAM weights"):
        load_network(path, NetworkOptions(variant="droid"))
    assert "layout:     lgu" in describe_checkpoint(path)


def test_bad_files_are_refused(tmp_path):
    sd = droid_state_dict()
    nested = tmp_path / "train_state.pth"
    torch.save({"model": sd, "step": 1000}, nested)
    with pytest.raises(InputError, match="non-tensor"):
        load_checkpoint(nested)
    code = tmp_path / "code.pth"
    with open(code, "wb") as f:
        pickle.dump(pickle.PicklingError("x"), f)  # an arbitrary object: weights_only refuses it
    with pytest.raises(InputError, match="not a plain weights file"):
        load_checkpoint(code)
    text = tmp_path / "notes.pth"
    text.write_text("hello")
    with pytest.raises(InputError):
        load_checkpoint(text)
    with pytest.raises(InputError, match="no such weights file"):
        load_checkpoint(tmp_path / "missing.pth")
    broken = dict(sd)
    del broken["module.update.agg.eta.0.bias"]
    path = tmp_path / "broken.pth"
    torch.save(broken, path)
    with pytest.raises(InputError, match="missing update.agg.eta.0.bias"):
        load_network(path, NetworkOptions(variant="droid"))


def test_lgu_initialised_from_droid_computes_droid():
    sd = droid_state_dict(seed=3)
    droid = network_from_state_dict(sd, NetworkOptions(variant="droid")).double()
    lgu = network_from_state_dict(sd, NetworkOptions(variant="lgu", lgu=LGUOptions(decay_level1_offsets=True))).double()
    g = torch.Generator().manual_seed(4)
    images = torch.randint(0, 256, (3, 3, 64, 96), generator=g, dtype=torch.uint8)
    with torch.no_grad():
        fd, fl = droid.encode_features(images), lgu.encode_features(images)
        assert torch.equal(fd, fl)
        net, inp = droid.encode_context(images)
        ii, jj = torch.tensor([0, 1, 2, 0]), torch.tensor([1, 2, 0, 2])
        coords = torch.rand(4, 8, 12, 2, generator=g, dtype=torch.float64) * torch.tensor([13.0, 9.0]) - 1
        motion = torch.randn(4, 4, 8, 12, generator=g, dtype=torch.float64)
        sd_state = droid.correlation(fd[ii], fd[jj])
        sl_state = lgu.correlation(fl[ii], fl[jj])
        assert sl_state.gaussian is not None
        ref_vol = all_pairs_volume(fd[ii], fd[jj])
        assert torch.equal(sl_state.levels[0], ref_vol)  # the mask is the identity
        for _ in range(2):  # the state returned by a lookup is used again
            cd, sd_state = droid.lookup(sd_state, coords)
            cl, sl_state = lgu.lookup(sl_state, coords)
            assert torch.allclose(cd, cl, rtol=0, atol=1e-12)  # measured 0
        od = droid.update(net[ii], inp[ii], cd, motion, ii)
        ol = lgu.update(net[ii], inp[ii], cl, motion, ii)
        # the KAN coefficients were computed in float32 at load time: rounding-level differences
        # (measured 9.4e-8, float32 rounding)
        for a, b in zip(od, ol):
            assert torch.allclose(a, b, rtol=1e-6, atol=1e-6), (a - b).abs().max()


def test_lgu_file_runs_under_the_rules_it_was_trained_with(tmp_path):
    """An LGU-layout file alone is LGU-SLAM's and runs as its code does; with the options file
    ``lgu-recon train`` writes beside it, under those options; ``--lgu-semantics`` overrides.
    The two rules compute different lookups from the same tensors, so the choice matters."""
    path = tmp_path / "lgu.pth"
    torch.save(lgu_state_dict(), path)
    bare = load_network_matcher("lgu", path)
    assert bare.network.options.lgu == LGUOptions.upstream()
    assert bare.weights()["semantics"] == "upstream" and "no lgu.json" in bare.weights()["reason"]
    assert "semantics:  upstream for the 'lgu' matcher (no lgu.json" in describe_checkpoint(path)

    trained = replace(LGUOptions(), theta_radius=2)
    written = write_options(path, NetworkOptions(variant="lgu", lgu=trained), trained_by="a test", step=7)
    assert written == tmp_path / "lgu.json" and torch.load(path, weights_only=True).keys() == lgu_state_dict().keys()
    own = load_network_matcher("lgu", path)
    assert own.network.options.lgu == trained
    assert own.weights()["semantics"] == "lgu-recon" and own.weights()["lgu"]["theta_radius"] == 2
    assert "semantics:  lgu-recon for the 'lgu' matcher (lgu.json beside the weights (written by a test))" \
        in describe_checkpoint(path)
    forced = load_network_matcher("lgu", path, options=NetworkMatcherOptions(lgu_semantics="upstream"))
    assert forced.network.options.lgu == LGUOptions.upstream()

    torch.manual_seed(0)
    f1, f2 = torch.randn(2, 1, 128, 8, 10)
    coords = coords_grid(8, 10)[None] + 0.5 * torch.randn(1, 8, 10, 2)  # samples over every border
    ours = load_network_matcher("lgu", path, options=NetworkMatcherOptions(lgu_semantics="lgu-recon")).network
    with torch.no_grad():
        a = bare.network.lookup(bare.network.correlation(f1, f2), coords)[0]
        b = ours.lookup(ours.correlation(f1, f2), coords)[0]
    assert float((a - b).norm() / a.norm()) > 0.22  # measured 0.332


def test_droid_weights_and_bad_options_files(tmp_path):
    path = tmp_path / "droid.pth"
    torch.save(droid_state_dict(), path)
    m = load_network_matcher("lgu", path)  # LGU modules set to compute DROID: exact under lgu-recon's rules
    assert m.network.options.lgu == LGUOptions() and m.weights()["layout"] == "droid"
    assert "semantics" not in load_network_matcher("droid", path).weights()
    (tmp_path / "droid.json").write_text('{"format": "something else"}')
    with pytest.raises(InputError, match=r"droid\.json: not the options of droid\.pth \(format is "
                                         r"'something else'.*--lgu-semantics"):
        load_network_matcher("lgu", path)
    (tmp_path / "droid.json").write_text(
        '{"format": "lgu-recon network options", "lgu": {"theta_radius": 1, "radius_of_doom": 3}}')
    with pytest.raises(InputError, match="unknown LGU options radius_of_doom"):
        load_network_matcher("lgu", path)
