"""The CALC network (Merrill & Huang, RSS 2018), layer for layer.

Encoder (all that is deployed): 120x160 grayscale -> conv1 5x5/64 s2 p4 -> ReLU -> maxpool 3/2
-> LRN -> conv2 4x4/128 s1 p2 -> ReLU -> maxpool 3/2 -> LRN -> conv3 3x3/4 -> ReLU -> flatten,
4x14x19 = 1,064 values. Caffe rounds pooling output sizes up, hence ``ceil_mode=True``; with
PyTorch's default floor rounding the descriptor would come out 936-D.

Decoder (training only): fc 1064 -> 1064 -> 2048 -> 3648, a sigmoid after each, regressing the
HOG descriptor of the other view of a homography pair.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

INPUT_HEIGHT, INPUT_WIDTH = 120, 160
DESCRIPTOR_SHAPE = (4, 14, 19)
DESCRIPTOR_DIM = 4 * 14 * 19  # 1,064
HOG_DIM = 3648

LRN_SIZE, LRN_ALPHA, LRN_BETA, LRN_K = 5, 1e-4, 0.75, 1.0


class ChannelWindowLRN(nn.Module):
    """Cross-channel LRN, b = a / (k + alpha/n * sum_window a^2)^beta, as Caffe defines it.

    Same maths as ``nn.LocalResponseNorm`` but the whole denominator k + alpha/n * (windowed sum
    of squares) is one 1x1 convolution: weights a fixed banded C x C matrix times alpha/n, bias
    k. oneDNN runs that (in bf16 on AMX CPUs) far faster than PyTorch's generic pad + avg_pool3d
    formulation, and folding the scale and k into it saves two passes over the activations.
    """

    def __init__(self, channels: int, size: int = LRN_SIZE, alpha: float = LRN_ALPHA,
                 beta: float = LRN_BETA, k: float = LRN_K):
        super().__init__()
        idx = torch.arange(channels)
        # PyTorch/Caffe window for size n: channels c - n//2 .. c + (n-1)//2
        offset = idx[None, :] - idx[:, None]
        band = ((offset >= -(size // 2)) & (offset <= (size - 1) // 2)).float() * (alpha / size)
        self.register_buffer("band", band.view(channels, channels, 1, 1), persistent=False)
        self.register_buffer("k", torch.full((channels,), float(k)), persistent=False)
        self.beta = beta

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        denom = F.conv2d(x * x, self.band.to(x.dtype), self.k.to(x.dtype))
        if self.beta == 0.75:
            # t^-0.75 = r * sqrt(r) with r = rsqrt(t): two cheap ops instead of a general pow
            r = torch.rsqrt(denom)
            return x * r * torch.sqrt(r)
        return x * denom.pow(-self.beta)


def make_lrn(channels: int, fast: bool) -> nn.Module:
    if fast:
        return ChannelWindowLRN(channels)
    return nn.LocalResponseNorm(LRN_SIZE, alpha=LRN_ALPHA, beta=LRN_BETA, k=LRN_K)


class CalcEncoder3(nn.Module):
    """The three deployed conv layers; output (N, 1064) before L2 normalisation."""

    def __init__(self, fast_lrn: bool = True):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 64, kernel_size=5, stride=2, padding=4)
        self.pool1 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        self.norm1 = make_lrn(64, fast_lrn)
        self.conv2 = nn.Conv2d(64, 128, kernel_size=4, stride=1, padding=2)
        self.pool2 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        self.norm2 = make_lrn(128, fast_lrn)
        self.conv3 = nn.Conv2d(128, 4, kernel_size=3, stride=1, padding=0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # max-pooling commutes with ReLU (both monotone), so ReLU runs on the 4x smaller pooled
        # tensor: the same numbers as conv -> ReLU -> pool, and the ReLU was a third of CPU time
        x = self.norm1(F.relu(self.pool1(self.conv1(x))))
        x = self.norm2(F.relu(self.pool2(self.conv2(x))))
        x = F.relu(self.conv3(x))
        return x.flatten(1)


def paper_forward(net: CalcEncoder3, x: torch.Tensor) -> torch.Tensor:
    """The layers in the paper's literal order (conv -> ReLU -> pool -> LRN): the reference that
    the faster ``CalcEncoder3.forward`` must equal, and the plain port the benchmark times."""
    x = net.norm1(net.pool1(F.relu(net.conv1(x))))
    x = net.norm2(net.pool2(F.relu(net.conv2(x))))
    return F.relu(net.conv3(x)).flatten(1)


class CalcDecoder(nn.Module):
    """Training-only head: descriptor -> predicted HOG (values in (0, 1))."""

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(DESCRIPTOR_DIM, 1064)
        self.fc2 = nn.Linear(1064, 2048)
        self.fc3 = nn.Linear(2048, HOG_DIM)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        z = torch.sigmoid(self.fc1(z))
        z = torch.sigmoid(self.fc2(z))
        return torch.sigmoid(self.fc3(z))


class CalcAutoencoder(nn.Module):
    def __init__(self, fast_lrn: bool = True):
        super().__init__()
        self.encoder = CalcEncoder3(fast_lrn)
        self.decoder = CalcDecoder()

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.encoder(x)
        return z, self.decoder(z)


def init_weights(module: nn.Module, seed: int) -> None:
    """Deterministic initialisation (Xavier for convs/linears, as Caffe's 'xavier' filler)."""
    gen = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            fan_in = m.weight[0].numel()
            fan_out = m.weight.shape[0] * (m.weight[0].numel() // m.weight.shape[1])
            bound = (6.0 / (fan_in + fan_out)) ** 0.5
            with torch.no_grad():
                m.weight.copy_(torch.rand(m.weight.shape, generator=gen) * 2 * bound - bound)
                m.bias.zero_()


@torch.no_grad()
def data_dependent_init(encoder: CalcEncoder3, x: torch.Tensor) -> None:
    """Centre each conv layer's pre-activations on real inputs (bias = minus the channel median).

    The network's inputs are non-negative (pixels, then ReLU + LRN outputs), so with zero-mean
    random weights each channel's response is dominated by a fixed-sign term: a channel is then
    always on (linear) or always off (dead). For conv3, with only 4 channels, that leaves one or
    two of the four alive at initialisation and training rarely revives them. Centring makes every
    channel fire on about half the inputs, layer by layer, before training starts.
    """
    x = x.float()
    for conv, rest in ((encoder.conv1, lambda h: encoder.norm1(encoder.pool1(F.relu(h)))),
                       (encoder.conv2, lambda h: encoder.norm2(encoder.pool2(F.relu(h)))),
                       (encoder.conv3, None)):
        pre = conv(x)
        conv.bias -= pre.transpose(0, 1).flatten(1).median(dim=1).values
        if rest is not None:
            x = rest(conv(x))
