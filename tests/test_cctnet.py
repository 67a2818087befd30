from dataclasses import replace

import numpy as np
import pytest
import torch

from model.baselines.overlap_transformer import OverlapTransformerNet
from model.cctnet import CCTNet, CCTNetConfig, build_model, count_parameters, prepare_input
from model.layers import build_ccm
from model.losses import overlap_regression_loss
from model.net_config import vertical_strides

WIDTH = 48  # test images are narrow: equivariance does not depend on W
TINY = CCTNetConfig(
    height=16,
    width=WIDTH,
    ccm_channels=(4, 4, 8, 8, 8, 8, 8, 8, 8),
    d_model=16,
    heads=2,
    ffn_dim=32,
    netvlad_clusters=8,
    descriptor_dim=16,
)
VARIANTS = {
    "cctnet": TINY,
    "cctnet_rtm_off": replace(TINY, rtm=False),
    "overlap_transformer": replace(TINY, arch="overlap_transformer"),
    "cctnet_position_bias": replace(TINY, relative_position_bias=True),
    "cctnet_spectrum": replace(TINY, azimuth_spectrum_bins=3, azimuth_spectrum_weight=2.0),
}
SHIFTS = (1, 7, 23, WIDTH - 1)


def _image(height: int, width: int = WIDTH, batch: int = 2, seed: int = 0) -> torch.Tensor:
    """Random range images in metres with ~20 % empty pixels, prepared as network input."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(2.0, 60.0, (batch, height, width)).astype(np.float32)
    r[rng.random(r.shape) < 0.2] = -1.0
    return prepare_input(r)


@pytest.mark.parametrize(
    ("height", "expected"),
    [
        (64, (2, 2, 2, 2, 2, 2, 1, 1, 1)),
        (32, (2, 2, 2, 2, 2, 1, 1, 1, 1)),
        (16, (2, 2, 2, 2, 1, 1, 1, 1, 1)),
        (128, (4, 2, 2, 2, 2, 2, 1, 1, 1)),
        (1, (1, 1, 1, 1, 1, 1, 1, 1, 1)),
    ],
)
def test_vertical_strides(height, expected):
    assert vertical_strides(height) == expected


@pytest.mark.parametrize("height", [64, 50, 32, 16, 128, 1])
def test_ccm_reaches_height_one_and_keeps_width(height):
    ccm = build_ccm(replace(TINY, height=height))
    out = ccm(torch.zeros(1, 1, height, 37))
    assert out.shape == (1, TINY.ccm_channels[-1], 1, 37)


def calibrated(config: CCTNetConfig, seed: int = 0) -> torch.nn.Module:
    """Random weights, BatchNorm statistics from one batch of random scans, eval mode.

    With untouched running statistics (mean 0, var 1) the untrained stack's activations drift so far that
    every scan gives nearly the same descriptor, and an invariance test would pass for a broken network.
    """
    torch.manual_seed(seed)
    net = build_model(config)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # cumulative average over the calibration batch
            m.reset_running_stats()
    net.train()
    with torch.no_grad():
        net(_image(config.height, batch=8, seed=seed + 100))
    return net.eval()


def _max_roll_difference(config: CCTNetConfig, seed: int = 0) -> tuple[float, float]:
    net = calibrated(config, seed)
    x = _image(config.height)
    with torch.no_grad():
        desc = net(x)
        feats = net.forward_features(x)
        d_desc, d_feat = 0.0, 0.0
        for k in SHIFTS:
            xr = torch.roll(x, k, dims=-1)
            d_desc = max(d_desc, (net(xr) - desc).abs().max().item())
            d_feat = max(d_feat, (net.forward_features(xr) - torch.roll(feats, k, -1)).abs().max().item())
    return d_desc, d_feat


@pytest.mark.parametrize("height", [64, 32, 16])
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_descriptor_is_yaw_invariant_and_features_equivariant(variant, height):
    d_desc, d_feat = _max_roll_difference(replace(VARIANTS[variant], height=height))
    assert d_desc < 1e-5
    assert d_feat < 1e-4


def test_position_bias_keeps_yaw_invariance_and_starts_as_no_bias():
    from model.layers import encode_with_bias

    config = replace(TINY, relative_position_bias=True)
    net = calibrated(config)
    plain = build_model(TINY).eval()
    loaded = plain.load_state_dict(net.state_dict(), strict=False)
    assert loaded.unexpected_keys == ["rtm.position_bias.table"] and not loaded.missing_keys
    x = _image(config.height)
    with torch.no_grad():
        torch.testing.assert_close(net(x), plain(x), rtol=0, atol=1e-6)  # a zero table changes nothing
        net.rtm.position_bias.table.copy_(torch.randn(WIDTH, generator=torch.Generator().manual_seed(0)) * 3)
        desc, feats = net(x), net.forward_features(x)
        assert (desc - plain(x)).abs().max().item() > 1e-3  # the bias is used ...
        for k in SHIFTS:  # ... and depends on the column offset alone
            xr = torch.roll(x, k, dims=-1)
            assert (net(xr) - desc).abs().max().item() < 1e-5
            assert (net.forward_features(xr) - torch.roll(feats, k, -1)).abs().max().item() < 1e-4
        with pytest.raises(ValueError, match="built for 48 columns"):
            net(_image(config.height, width=WIDTH + 2))
    # the layer computed from its parts is the layer itself (training mode, no dropout)
    layer = net.rtm.encoder.train()
    tokens = torch.randn(2, WIDTH, config.d_model)
    bias = net.rtm.position_bias(WIDTH).detach()
    torch.testing.assert_close(encode_with_bias(layer, tokens, bias), layer(tokens, src_mask=bias))


def test_spectrum_term_is_the_weighted_dft_magnitude_beside_the_netvlad_descriptor():
    config = VARIANTS["cctnet_spectrum"]
    assert config.output_dim == TINY.descriptor_dim + TINY.d_model * 3
    net = calibrated(config)
    plain = build_model(TINY).eval()
    assert not plain.load_state_dict(net.state_dict()).missing_keys  # the term has no weights
    x = _image(config.height)
    with torch.no_grad():
        out, netvlad, feats = net(x), plain(x), net.forward_features(x)
    assert out.shape == (2, config.output_dim)
    weight = config.azimuth_spectrum_weight
    torch.testing.assert_close(out[:, :TINY.descriptor_dim], netvlad / np.sqrt(1 + weight))
    magnitudes = torch.fft.rfft(feats, dim=-1).abs()[:, :, 1:4].flatten(1)  # bins 1..3, channel-major
    expected = torch.nn.functional.normalize(magnitudes, dim=1) * np.sqrt(weight / (1 + weight))
    torch.testing.assert_close(out[:, TINY.descriptor_dim:], expected, rtol=1e-4, atol=1e-5)
    # the cosine of two outputs is the weighted mean of the two terms' cosines
    spectra = torch.nn.functional.normalize(magnitudes, dim=1)
    cos = (out[0] @ out[1]).item()
    parts = (netvlad[0] @ netvlad[1]).item() + weight * (spectra[0] @ spectra[1]).item()
    assert cos == pytest.approx(parts / (1 + weight), abs=1e-5)


def test_spectrum_config_is_validated():
    with pytest.raises(ValueError, match="azimuth_spectrum_bins must be in"):
        replace(TINY, azimuth_spectrum_bins=WIDTH // 2 + 1)
    with pytest.raises(ValueError, match="azimuth_spectrum_bins must be in"):
        replace(TINY, azimuth_spectrum_bins=-1)
    with pytest.raises(ValueError, match="CCTNet option"):
        replace(TINY, arch="overlap_transformer", azimuth_spectrum_bins=2)
    with pytest.raises(ValueError, match="weight must be positive"):
        replace(TINY, azimuth_spectrum_bins=2, azimuth_spectrum_weight=0.0)
    config = VARIANTS["cctnet_spectrum"]
    assert CCTNetConfig.from_dict(config.to_dict()) == config
    assert TINY.output_dim == TINY.descriptor_dim


@pytest.mark.parametrize("height", [64, 32, 16])
def test_zero_padding_ablation_breaks_invariance(height):
    """The same test fails for the CCM-off network, so it can catch a broken ring."""
    d_desc, d_feat = _max_roll_difference(replace(TINY, height=height, circular=False))
    assert d_desc > 1e-3
    assert d_feat > 1e-3


def test_full_size_config_shape_and_invariance():
    config = CCTNetConfig()
    net = calibrated(config)
    x = _image(64, 900, batch=1)
    other = _image(64, 900, batch=1, seed=1)
    with torch.no_grad():
        feats = net.forward_features(x)
        desc = net.forward_head(feats)
        desc_rolled = net(torch.roll(x, 333, -1))
        desc_other = net(other)
    assert feats.shape == (1, config.d_model, 900)
    assert desc.shape == (1, 256)
    assert (desc - desc_rolled).abs().max().item() < 1e-5
    assert (desc - desc_other).abs().max().item() > 1e-3  # the invariance above is not a constant output


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_descriptors_are_unit_norm_and_distinguish_inputs(variant):
    net = calibrated(VARIANTS[variant])
    with torch.no_grad():
        d = net(_image(16, batch=4))
    torch.testing.assert_close(d.norm(dim=1), torch.ones(4))
    assert (d[0] - d[1]).abs().max() > 1e-2


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_parameter_gets_a_gradient(variant):
    torch.manual_seed(0)
    net = build_model(VARIANTS[variant]).train()
    x = _image(16, batch=4)
    d = net(x)
    overlap = torch.tensor([[0.9, 0.1], [0.2, 0.7]])
    overlap_regression_loss(d[:2], d[2:], overlap).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert missing == []
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("train", [False, True])
def test_all_invalid_images_give_no_nan(variant, train):
    torch.manual_seed(0)
    net = build_model(VARIANTS[variant]).train(train)
    x = prepare_input(np.full((2, 16, WIDTH), -1.0, dtype=np.float32))
    assert torch.all(x == 0)
    d = net(x)
    assert torch.isfinite(d).all()
    if train:
        d.sum().backward()
        assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_prepare_input_maps_empty_to_zero_and_scales():
    r = np.array([[[-1.0, 25.0], [np.nan, 50.0]]], dtype=np.float32)
    x = prepare_input(r, scale=50.0)
    assert x.shape == (1, 1, 2, 2)
    assert x.flatten().tolist() == [0.0, 0.5, 0.0, 1.0]
    with pytest.raises(ValueError, match=r"\[B, H, W\]"):
        prepare_input(np.zeros((2, 2)))


def test_wrong_input_shape_is_rejected():
    net = build_model(TINY)
    with pytest.raises(ValueError, match="expected input"):
        net(torch.zeros(1, 1, 32, WIDTH))


def test_build_model_switches_architecture():
    assert isinstance(build_model(TINY), CCTNet)
    assert isinstance(build_model(VARIANTS["overlap_transformer"]), OverlapTransformerNet)
    # rtm off removes exactly the two attention convolutions
    removed = count_parameters(build_model(TINY)) - count_parameters(build_model(VARIANTS["cctnet_rtm_off"]))
    assert removed == 3 + 2 * 7  # ECA kernel 3 on 8 channels, spatial 2->1 conv 1x7


def test_config_round_trip_and_validation():
    data = TINY.to_dict()
    assert data["ccm_channels"] == list(TINY.ccm_channels)
    assert CCTNetConfig.from_dict(data) == TINY
    with pytest.raises(ValueError, match="unknown CCTNetConfig fields"):
        CCTNetConfig.from_dict({**data, "bogus": 1})
    with pytest.raises(ValueError, match="arch"):
        CCTNetConfig(arch="resnet")
    with pytest.raises(ValueError, match="multiple of heads"):
        CCTNetConfig(d_model=30, heads=4)
    with pytest.raises(ValueError, match="ccm_channels"):
        CCTNetConfig(ccm_channels=(4, 4))
    with pytest.raises(ValueError, match="CCTNet option"):
        CCTNetConfig(arch="overlap_transformer", relative_position_bias=True)
    biased = replace(TINY, relative_position_bias=True)
    assert CCTNetConfig.from_dict(biased.to_dict()) == biased


@pytest.mark.parametrize("variant", ["cctnet", "overlap_transformer"])
def test_a_few_adam_steps_fit_fixed_overlap_targets(variant):
    """End-to-end learning signal: the Eq. (9) loss on a fixed batch must drop clearly within 12 steps."""
    torch.manual_seed(0)
    net = build_model(VARIANTS[variant]).train()
    x = _image(16, width=24, batch=6, seed=3)
    target = torch.rand(3, 3, generator=torch.Generator().manual_seed(0))
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3)
    losses = []
    for _ in range(12):
        d = net(x)
        loss = overlap_regression_loss(d[:3], d[3:], target)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
