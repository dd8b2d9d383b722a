import numpy as np
import pytest
import torch
from torch import nn

from calc_core.model import (DESCRIPTOR_DIM, HOG_DIM, CalcAutoencoder, CalcEncoder3, ChannelWindowLRN,
                             init_weights, paper_forward)


def test_descriptor_is_1064_for_120x160():
    net = CalcEncoder3()
    out = net(torch.rand(2, 1, 120, 160))
    assert out.shape == (2, DESCRIPTOR_DIM) == (2, 1064)


def test_layer_shapes_follow_the_paper():
    net = CalcEncoder3()
    x = torch.rand(1, 1, 120, 160)
    x = net.conv1(x)
    assert x.shape[1:] == (64, 62, 82)
    x = net.pool1(x)
    assert x.shape[1:] == (64, 31, 41)
    x = net.pool2(net.conv2(x))
    assert x.shape[1:] == (128, 16, 21)
    assert net.conv3(x).shape[1:] == (4, 14, 19)


def test_floor_pooling_would_give_936_dims():
    """Regression guard for Caffe's ceil rounding: floor mode loses a row/column per pool."""
    net = CalcEncoder3()
    net.pool1 = nn.MaxPool2d(3, 2, ceil_mode=False)
    net.pool2 = nn.MaxPool2d(3, 2, ceil_mode=False)
    assert net(torch.rand(1, 1, 120, 160)).shape[1] == 936


def test_decoder_outputs_hog_sized_sigmoid():
    with torch.no_grad():
        z, pred = CalcAutoencoder()(torch.rand(3, 1, 120, 160))
    assert pred.shape == (3, HOG_DIM) == (3, 3648)
    assert float(pred.min()) > 0 and float(pred.max()) < 1


@pytest.mark.parametrize("channels", [64, 128])
def test_channel_window_lrn_equals_pytorch_lrn(channels):
    x = torch.rand(2, channels, 7, 9) * 30
    ref = nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=1.0)(x)
    assert torch.allclose(ChannelWindowLRN(channels)(x), ref, rtol=1e-5, atol=1e-6)


def test_lrn_by_hand_for_one_channel_window():
    x = torch.zeros(1, 5, 1, 1)
    x[0, :, 0, 0] = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    out = ChannelWindowLRN(5)(x)
    # channel 2 sees all five: 1 + 1e-4/5 * 55
    expected = 3.0 / (1 + 1e-4 / 5 * 55) ** 0.75
    assert out[0, 2, 0, 0].item() == pytest.approx(expected, rel=1e-6)
    # channel 0 sees channels 0..2: 1 + 4 + 9 = 14
    assert out[0, 0, 0, 0].item() == pytest.approx(1.0 / (1 + 1e-4 / 5 * 14) ** 0.75, rel=1e-6)


def test_init_is_deterministic_per_seed():
    a, b, c = CalcEncoder3(), CalcEncoder3(), CalcEncoder3()
    init_weights(a, 3), init_weights(b, 3), init_weights(c, 4)
    assert torch.equal(a.conv2.weight, b.conv2.weight)
    assert not torch.equal(a.conv2.weight, c.conv2.weight)


def test_data_dependent_init_wakes_every_conv3_channel():
    from calc_core.model import data_dependent_init
    net = CalcEncoder3()
    init_weights(net, 0)
    x = torch.rand(32, 1, 120, 160)

    def alive(n):
        with torch.no_grad():
            h = n.norm2(n.pool2(torch.relu(n.conv2(n.norm1(n.pool1(torch.relu(n.conv1(x))))))))
            return (n.conv3(h) > 0).float().mean(dim=(0, 2, 3))

    before = alive(net)
    assert (before < 0.05).any() or (before > 0.95).any()  # non-negative inputs: fixed-sign channels
    data_dependent_init(net, x)
    after = alive(net)
    assert ((after > 0.3) & (after < 0.7)).all()


def test_forward_equals_the_paper_layer_order():
    """ReLU is applied after pooling for speed; check it equals conv -> ReLU -> pool -> LRN."""
    net = CalcEncoder3(fast_lrn=False)
    init_weights(net, 1)
    x = torch.rand(3, 1, 120, 160)
    with torch.no_grad():
        ref = paper_forward(net, x)
        assert torch.allclose(net(x), ref, atol=1e-6)
        fast = CalcEncoder3(fast_lrn=True)
        fast.load_state_dict(net.state_dict())
        assert torch.allclose(fast(x), ref, rtol=1e-4, atol=1e-6)
