import pytest
import torch
import torch.nn.functional as F

from model.layers import (
    ChannelAttention,
    CircularConv2d,
    RangeAttention,
    SpatialAttention,
    circular_padding,
    eca_kernel_size,
    wrap_columns,
)


@pytest.mark.parametrize(
    ("kernel_w", "stride_w", "width", "expected"),
    [
        # Eq. (6), w mod S_w == 0: pad_w = max(K_w - S_w, 0); Eq. (4)-(5): left = floor(pad_w / 2)
        (3, 1, 900, (1, 1)),  # pad_w = 2
        (5, 1, 900, (2, 2)),  # pad_w = 4
        (1, 1, 900, (0, 0)),  # single-column kernel: no padding
        (3, 2, 900, (0, 1)),  # pad_w = 1 -> left 0, right 1
        (5, 3, 9, (1, 1)),  # pad_w = 2
        (4, 4, 8, (0, 0)),  # pad_w = 0
        (6, 4, 8, (1, 1)),  # pad_w = 2
        (2, 4, 8, (0, 0)),  # K_w < S_w: max(.., 0)
        # Eq. (6), w mod S_w != 0: pad_w = max(K_w - w mod S_w, 0)
        (3, 2, 901, (1, 1)),  # 901 mod 2 = 1 -> pad_w = 2
        (5, 3, 10, (2, 2)),  # 10 mod 3 = 1 -> pad_w = 4
        (7, 4, 10, (2, 3)),  # 10 mod 4 = 2 -> pad_w = 5
        (2, 4, 10, (0, 0)),  # 10 mod 4 = 2 -> pad_w = 0
        (1, 4, 10, (0, 0)),  # 10 mod 4 = 2 -> max(-1, 0) = 0
    ],
)
def test_padding_rule_table(kernel_w, stride_w, width, expected):
    assert circular_padding(kernel_w, stride_w, width) == expected


@pytest.mark.parametrize(
    ("kernel_w", "stride_w", "width"), [(3, 1, 11), (3, 2, 10), (3, 2, 11), (7, 4, 10), (5, 3, 9)]
)
def test_output_width_is_ceil_w_over_stride(kernel_w, stride_w, width):
    conv = CircularConv2d(1, 1, (1, kernel_w), (1, stride_w))
    out = conv(torch.zeros(1, 1, 1, width))
    assert out.shape[-1] == -(-width // stride_w)


def test_padding_rejects_nonpositive():
    with pytest.raises(ValueError):
        circular_padding(3, 0, 10)


def test_wrap_columns_matches_eq3_and_wraps_wider_than_image():
    x = torch.arange(4.0).view(1, 1, 1, 4)
    assert wrap_columns(x, 1, 2).flatten().tolist() == [3, 0, 1, 2, 3, 0, 1]
    assert wrap_columns(x, 6, 0).flatten().tolist() == [2, 3, 0, 1, 2, 3, 0, 1, 2, 3]


def _ones_conv(kernel, circular, stride=(1, 1)):
    conv = CircularConv2d(1, 1, kernel, stride, circular=circular, bias=False)
    with torch.no_grad():
        conv.conv.weight.fill_(1.0)
    return conv


def test_known_values_circular_vs_zero_padding():
    x = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 1, 1, 4)
    # 1x3 box filter: circular sums wrap around the ends, zero padding loses the far column
    assert _ones_conv((1, 3), True)(x).flatten().tolist() == [7, 6, 9, 8]
    assert _ones_conv((1, 3), False)(x).flatten().tolist() == [3, 6, 9, 7]


def test_vertical_padding_is_zero_and_stride_applies():
    x = torch.ones(1, 1, 4, 5)
    out = _ones_conv((3, 3), True, stride=(2, 1))(x)
    # rows: (4 + 2 - 3) // 2 + 1 = 2; top output row sees one zero row -> 2 * 3 = 6 ones
    assert out.shape == (1, 1, 2, 5)
    assert torch.all(out[0, 0, 0] == 6)


def test_matches_torch_circular_pad_reference():
    torch.manual_seed(0)
    conv = CircularConv2d(3, 5, (3, 5), (2, 1))
    x = torch.randn(2, 3, 8, 13)
    ref = F.conv2d(F.pad(F.pad(x, (2, 2, 0, 0), mode="circular"), (0, 0, 1, 1)), conv.conv.weight,
                   conv.conv.bias, stride=(2, 1))
    torch.testing.assert_close(conv(x), ref)


@pytest.mark.parametrize("shift", [1, 5, 12])
def test_circular_conv_is_exactly_shift_equivariant(shift):
    torch.manual_seed(1)
    conv = CircularConv2d(2, 4, (5, 5), (2, 1))
    x = torch.randn(1, 2, 16, 24)
    rolled = conv(torch.roll(x, shift, -1))
    torch.testing.assert_close(rolled, torch.roll(conv(x), shift, -1), rtol=0, atol=1e-6)
    zero = CircularConv2d(2, 4, (5, 5), (2, 1), circular=False)
    assert (zero(torch.roll(x, shift, -1)) - torch.roll(zero(x), shift, -1)).abs().max() > 1e-3


def test_shape_check():
    with pytest.raises(ValueError, match=r"\[B, 2, H, W\]"):
        CircularConv2d(2, 1, (3, 3))(torch.zeros(1, 3, 4, 4))


@pytest.mark.parametrize(("channels", "k"), [(8, 3), (16, 3), (64, 3), (128, 5), (256, 5), (1024, 5)])
def test_eca_kernel_size(channels, k):
    # |log2(C)/2 + 1/2| rounded up to odd, at least 3: C=64 -> 3.5 -> 3; C=128 -> 4 -> 5
    assert eca_kernel_size(channels) == k


def test_channel_attention_is_shift_invariant_and_in_unit_range():
    torch.manual_seed(2)
    att = ChannelAttention(16)
    x = torch.randn(2, 16, 1, 30)
    w = att(x)
    assert w.shape == (2, 16, 1, 1)
    assert torch.all((w > 0) & (w < 1))
    torch.testing.assert_close(att(torch.roll(x, 7, -1)), w)


def test_spatial_attention_rolls_with_input():
    torch.manual_seed(3)
    att = SpatialAttention((1, 7))
    x = torch.randn(2, 16, 1, 30)
    torch.testing.assert_close(att(torch.roll(x, 7, -1)), torch.roll(att(x), 7, -1))


def test_range_attention_is_eq7_reweighting():
    torch.manual_seed(4)
    att = RangeAttention(8)
    x = torch.randn(2, 8, 1, 20)
    wc = att.channel(x)
    weights = wc * att.spatial(x * wc)  # F_RTM(A_CCM)
    torch.testing.assert_close(att(x), weights * x)
