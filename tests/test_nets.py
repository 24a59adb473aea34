import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from director import nets
from director.dists import MSEDist, OneHotDist


def test_get_act_and_norm_names():
    assert isinstance(nets.get_act("elu"), nn.ELU)
    assert isinstance(nets.get_act("none"), nn.Identity)
    with pytest.raises(ValueError, match="known: elu, relu, silu, tanh, none"):
        nets.get_act("gelu")
    norm = nets.get_norm("layer", 7)
    assert isinstance(norm, nn.LayerNorm) and norm.eps == 1e-3 and norm.normalized_shape == (7,)
    assert isinstance(nets.get_norm("layer", 7, conv=True), nets.ChannelNorm)
    assert isinstance(nets.get_norm("none", 7), nn.Identity)
    with pytest.raises(ValueError, match="known: layer, none"):
        nets.get_norm("batch", 7)


def test_dense_bias_only_without_norm_and_glorot_init():
    with_norm = nets.Dense(30, 50, norm="layer")
    assert with_norm.linear.bias is None
    without = nets.Dense(30, 50, norm="none")
    assert without.linear.bias is not None and torch.all(without.linear.bias == 0)
    limit = math.sqrt(6 / (30 + 50))
    assert with_norm.linear.weight.abs().max() <= limit
    assert with_norm.linear.weight.abs().max() > 0.9 * limit
    x = torch.randn(4, 30)
    out = with_norm(x)
    assert out.shape == (4, 50)
    # Linear -> LN -> ELU by hand.
    expected = F.elu(F.layer_norm(x @ with_norm.linear.weight.T, (50,), eps=1e-3))
    torch.testing.assert_close(out, expected)


@pytest.mark.parametrize("lead", [(5,), (3, 4)])
def test_mlp_shapes_any_leading_dims(lead):
    mlp = nets.MLP(12, (), layers=2, units=16, dist="mse")
    dist = mlp(torch.randn(*lead, 12))
    assert isinstance(dist, MSEDist) and dist.mode().shape == lead
    feats = nets.MLP(12, None, layers=2, units=16)(torch.randn(*lead, 12))
    assert feats.shape == (*lead, 16)
    onehot = nets.MLP(12, (8, 8), layers=1, units=16, dist="onehot", unimix=0.01)(torch.randn(*lead, 12))
    assert isinstance(onehot, OneHotDist)
    assert onehot.sample().shape == (*lead, 8, 8) and onehot.entropy().shape == lead
    with pytest.raises(ValueError, match=r"expects inputs \[\.\.\., 12\]"):
        mlp(torch.randn(3, 11))


def test_mlp_flattening_matches_per_element_application():
    mlp = nets.MLP(6, (3,), layers=2, units=8, dist="mse")
    x = torch.randn(2, 5, 6)
    batched = mlp(x).mode()
    single = torch.stack([torch.stack([mlp(x[i, j]).mode() for j in range(5)]) for i in range(2)])
    torch.testing.assert_close(batched, single)


def test_concat_inputs_flattens_to_reference_rank_and_casts():
    values = {
        "deter": torch.randn(2, 3, 16),
        "stoch": torch.randn(2, 3, 4, 4, dtype=torch.float64),
        "skill": torch.randn(2, 3, 2, 2),
    }
    out = nets.concat_inputs(values, ["deter", "stoch", "skill"])
    assert out.shape == (2, 3, 16 + 16 + 4) and out.dtype == torch.float32
    torch.testing.assert_close(out[..., 16:32], values["stoch"].reshape(2, 3, 16).float())
    torch.testing.assert_close(out[..., 32:], values["skill"].reshape(2, 3, 4))
    # Reference key not among the inputs (the goal decoder's `dims='context'`).
    only_skill = nets.concat_inputs(values, ["skill"], ref="deter")
    assert only_skill.shape == (2, 3, 4)
    with pytest.raises(KeyError, match="goal"):
        nets.concat_inputs(values, ["deter", "goal"])


def test_channel_norm_is_per_pixel_layer_norm():
    norm = nets.ChannelNorm(6)
    with torch.no_grad():
        norm.norm.weight.uniform_(0.5, 1.5)
        norm.norm.bias.uniform_(-1, 1)
    x = torch.randn(2, 6, 5, 4).to(memory_format=torch.channels_last)
    expected = F.layer_norm(x.permute(0, 2, 3, 1), (6,), norm.norm.weight, norm.norm.bias, eps=1e-3)
    torch.testing.assert_close(norm(x), expected.permute(0, 3, 1, 2))


@pytest.mark.parametrize("depth", [16, 64])
@pytest.mark.parametrize("channels", [3, 1])
def test_conv_encoder_shapes(depth, channels):
    enc = nets.ConvEncoder(channels, depth=depth)
    assert enc.out_shape == (2, 2, 8 * depth) and enc.out_dim == 2 * 2 * 8 * depth
    out = enc(torch.rand(2, 3, 64, 64, channels))
    assert out.shape == (2, 3, enc.out_dim)
    assert all(conv.bias is None for conv in enc.modules() if isinstance(conv, nn.Conv2d))


def test_conv_encoder_matches_plain_nchw_computation():
    enc = nets.ConvEncoder(3, depth=4)
    x = torch.rand(2, 64, 64, 3)
    h = x.permute(0, 3, 1, 2).contiguous()
    for conv in [m for m in enc.net if isinstance(m, nn.Conv2d)]:
        h = F.conv2d(h, conv.weight.contiguous(), stride=2)
        h = F.layer_norm(h.permute(0, 2, 3, 1), (h.shape[1],), eps=1e-3).permute(0, 3, 1, 2)
        h = F.elu(h)
    expected = h.permute(0, 2, 3, 1).reshape(2, -1)  # flattened in (H, W, C) order
    torch.testing.assert_close(enc(x), expected)


def test_conv_encoder_parameter_count_matches_the_reference():
    # The reference's count: 4 convs without bias + LN = 2.76 M at depth 64 on RGB.
    count = sum(p.numel() for p in nets.ConvEncoder(3, depth=64).parameters())
    convs = 16 * (3 * 64 + 64 * 128 + 128 * 256 + 256 * 512)
    assert count == convs + 2 * (64 + 128 + 256 + 512)


def test_conv_encoder_rejects_wrong_image_shape():
    with pytest.raises(ValueError, match=r"\[\.\.\., 64, 64, 3\]"):
        nets.ConvEncoder(3, depth=4)(torch.rand(2, 64, 64, 1))


def test_conv_decoder_matches_plain_nchw_computation():
    torch.manual_seed(0)
    dec = nets.ConvDecoder(10, 3, depth=4)
    with torch.no_grad():  # a random bias and norm parameters, so that each one's place shows
        for module in dec.net.modules():
            for name in ("bias", "weight") if not isinstance(module, nn.ConvTranspose2d) else ("bias",):
                if getattr(module, name, None) is not None:
                    getattr(module, name).uniform_(-0.5, 0.5)
    x = torch.randn(2, 3, 10)
    convs = [m for m in dec.net if isinstance(m, nn.ConvTranspose2d)]
    norms = [m for m in dec.net if not isinstance(m, nn.ConvTranspose2d) and list(m.parameters())]
    h = x.reshape(6, 10, 1, 1)
    for i, conv in enumerate(convs):
        h = F.conv_transpose2d(h, conv.weight.contiguous(), conv.bias, stride=2)
        if i < len(convs) - 1:
            norm = norms[i]
            h = F.layer_norm(h.permute(0, 2, 3, 1), (h.shape[1],), *norm.parameters(), eps=1e-3)
            h = F.elu(h).permute(0, 3, 1, 2)
    expected = torch.sigmoid(h.permute(0, 2, 3, 1)).reshape(2, 3, 64, 64, 3)  # (H, W, C): row i, column j
    torch.testing.assert_close(dec(x), expected)


@pytest.mark.parametrize("depth", [16, 64])
@pytest.mark.parametrize("channels", [3, 1])
def test_conv_decoder_shapes_and_range(depth, channels):
    dec = nets.ConvDecoder(40, channels, depth=depth)
    out = dec(torch.randn(2, 3, 40) * 3)
    assert out.shape == (2, 3, 64, 64, channels) and out.dtype == torch.float32
    assert out.min() >= 0 and out.max() <= 1
    convs = [m for m in dec.net if isinstance(m, nn.ConvTranspose2d)]
    assert [c.out_channels for c in convs] == [4 * depth, 2 * depth, depth, channels]
    assert [c.bias is not None for c in convs] == [False, False, False, True]


def test_conv_decoder_intermediate_sizes_and_parameter_count():
    dec = nets.ConvDecoder(2048, 3, depth=64)
    sizes, h = [], torch.zeros(1, 2048, 1, 1)
    for layer in dec.net:
        h = layer(h)
        if isinstance(layer, nn.ConvTranspose2d):
            sizes.append(h.shape[-1])
    assert sizes == [5, 13, 30, 64]
    count = sum(p.numel() for p in dec.parameters())
    convs = 25 * 2048 * 256 + 25 * 256 * 128 + 36 * 128 * 64 + 36 * 64 * 3
    assert count == convs + 3 + 2 * (256 + 128 + 64)  # ≈ 14.2 M, as the reference's decoder


def test_conv_decoder_rejects_kernels_of_wrong_size():
    with pytest.raises(ValueError, match="produce 62x62 images, not 64x64"):
        nets.ConvDecoder(16, 3, depth=4, kernels=(5, 5, 6, 4))


def test_norm_gru_cell_against_hand_computation():
    torch.manual_seed(0)
    in_dim, size = 3, 4
    cell = nets.NormGRUCell(in_dim, size)
    assert cell.linear.bias is None and cell.norm.normalized_shape == (3 * size,)
    with torch.no_grad():
        cell.linear.weight.copy_(torch.linspace(-1, 1, 3 * size * (size + in_dim)).reshape(3 * size, -1))
        cell.norm.weight.copy_(torch.linspace(0.5, 1.5, 3 * size))
        cell.norm.bias.copy_(torch.linspace(-0.2, 0.2, 3 * size))
    x = torch.randn(2, in_dim)
    deter = torch.rand(2, size) * 2 - 1
    z = torch.cat([deter, x], -1) @ cell.linear.weight.T
    mu = z.mean(-1, keepdim=True)
    var = ((z - mu) ** 2).mean(-1, keepdim=True)
    z = (z - mu) / torch.sqrt(var + 1e-3) * cell.norm.weight + cell.norm.bias
    r, c, u = z[:, :size], z[:, size:2 * size], z[:, 2 * size:]
    r = 1 / (1 + torch.exp(-r))
    c = torch.tanh(r * c)
    u = 1 / (1 + torch.exp(-(u - 1)))
    expected = u * c + (1 - u) * deter
    out = cell(x, deter)
    assert out.shape == (2, size)
    torch.testing.assert_close(out, expected)


def test_norm_gru_cell_leading_dims_and_bounded_state():
    cell = nets.NormGRUCell(5, 8)
    deter = torch.zeros(2, 3, 8)
    for _ in range(20):
        deter = cell(torch.randn(2, 3, 5) * 10, deter)
    assert deter.shape == (2, 3, 8) and deter.abs().max() < 1


def test_modules_run_under_bf16_autocast():
    enc = nets.ConvEncoder(3, depth=4)
    dec = nets.ConvDecoder(enc.out_dim, 3, depth=4)
    mlp = nets.MLP(enc.out_dim, (4,), layers=1, units=8, dist="normal")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        feat = enc(torch.rand(2, 64, 64, 3))
        image = dec(feat)
        action = mlp(feat)
    assert image.dtype == torch.float32 and action.mean.dtype == torch.float32


def test_layer_norm_of_a_bf16_input_gets_float32_gradients_for_its_scale_and_offset():
    # 64k rows of 16 channels (a decoder map's size class): torch's bf16 layer norm sums the scale and
    # offset gradients in bf16 and lands tens of % off; normalising in float32 leaves the inputs' rounding.
    torch.manual_seed(0)
    x, grad_out = torch.randn(65536, 16), torch.randn(65536, 16)
    norm = nets.LayerNorm(16)
    exact = torch.autograd.grad(norm(x), [norm.weight, norm.bias], grad_out)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = x.to(torch.bfloat16)
        y = norm(low)
    assert y.dtype == torch.bfloat16  # the next layer still gets bf16
    grads = torch.autograd.grad(y, [norm.weight, norm.bias], grad_out.to(torch.bfloat16))
    for grad, ref in zip(grads, exact):
        assert grad.dtype == torch.float32
        assert (grad - ref).norm() / ref.norm() < 0.01
    torch.testing.assert_close(y.float(), norm(low.float()), atol=0.02, rtol=0.01)


def test_point_transposed_conv_equals_the_convolution():
    from director.nets import PointConvTranspose2d
    torch.manual_seed(0)
    for bias in (False, True):
        layer = PointConvTranspose2d(32, 8, 5, stride=2, bias=bias)
        x = torch.randn(7, 32, 1, 1, requires_grad=True)
        fast = layer(x)
        slow = torch.nn.functional.conv_transpose2d(x, layer.weight, layer.bias, stride=2)
        assert fast.shape == (7, 8, 5, 5)
        torch.testing.assert_close(fast, slow)
        grads_fast = torch.autograd.grad(fast.square().sum(), [x, layer.weight])
        grads_slow = torch.autograd.grad(slow.square().sum(), [x, layer.weight])
        for a, b in zip(grads_fast, grads_slow):
            torch.testing.assert_close(a, b)
        bigger = torch.randn(2, 32, 3, 3)  # other inputs take the convolution path
        torch.testing.assert_close(layer(bigger),
                                   torch.nn.functional.conv_transpose2d(bigger, layer.weight, layer.bias, stride=2))


@pytest.mark.parametrize("norm", ["layer", "none"])
def test_dense_partial_projections_sum_to_the_dense_of_the_concatenation(norm):
    """`Dense.partial` (docs/algorithm.md §1.3): a Dense over concat(a, b) is activate(partial(a, bias=True) +
    partial(b, bias=False)), the bias counted once; without a norm the Linear has a (non-zero here) bias."""
    torch.manual_seed(0)
    dense = nets.Dense(7, 6, norm=norm)
    if dense.linear.bias is not None:
        with torch.no_grad():
            dense.linear.bias.copy_(torch.linspace(-1.0, 1.0, 6))
    a, b = torch.randn(2, 3, 4), torch.randn(2, 3, 3)
    split = dense.activate(dense.partial(a, 0, 4, bias=True) + dense.partial(b, 4, 7, bias=False))
    torch.testing.assert_close(split, dense(torch.cat([a, b], -1)))
    bias = dense.linear.bias if norm == "none" else torch.zeros(6)
    torch.testing.assert_close(dense.partial(b, 4, 7, bias=True) - dense.partial(b, 4, 7, bias=False),
                               bias.expand(2, 3, 6))
