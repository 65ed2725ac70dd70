"""The networks of the `autoencoder` method (thesis 3.5.3): a DenseNet encoder and a transposed-conv decoder.

    enc = Encoder(controls=C)            # (B, 1, 256, 256) -> (B, C*6) in (0, 1)
    dec = Decoder(controls=C)            # (B, C*6)         -> (B, 1, 256, 256) in (0, 1)

Both work on single-channel images: the prepared (gray, Gaussian k7 sigma 5) comparison images of
rigfit_trainer.imaging, resized to 256 x 256 when the registration renders at another size.

Encoder (Table 3.2, a torchvision-style DenseNet [Huang et al. 2016], as in the thesis's sources):

    Conv2d(1, 64, 7x7, 2, 3) - BN - ReLU - MaxPool2d(3x3, 2, 1)      (B, 64, 64, 64)
    DenseBlock(4 layers)  -> 64 + 4*4 = 80     Transition -> 40,  /2  (B, 40, 32, 32)
    DenseBlock(8 layers)  -> 40 + 8*4 = 72     Transition -> 36,  /2  (B, 36, 16, 16)
    DenseBlock(16 layers) -> 36 + 16*4 = 100   Transition -> 50,  /2  (B, 50, 8, 8)
    DenseBlock(12 layers) -> 50 + 12*4 = 98                           (B, 98, 8, 8)
    BN - ReLU - AdaptiveAvgPool2d(1) - Linear(98, C*6) - sigmoid      (B, C*6)

  each dense layer is BN-ReLU-Conv2d(1x1, 1, 0) to bn_size*k channels, BN-ReLU-Conv2d(3x3, 1, 1) to k
  channels, concatenated to its input; each transition is BN-ReLU-Conv2d(1x1, 1, 0) halving the channels
  (compression 0.5) then AvgPool2d(2x2, 2, 0).
  Widths: the thesis gives no growth rate, but its classifier is Linear(98, 6), and torchvision's
  DenseNet (64 stem features, bn_size 4, compression 0.5) reaches exactly 98 features after blocks of
  4, 8, 16, 12 layers only with growth rate k = 4 (k = 32, DenseNet-121's, would give 728). So the
  faithful default is k = 4, 64 stem features, bn_size 4 (1x1 bottleneck to 16 channels).
  DEVIATION: the thesis fitted one bone (6 values); here the head is widened to 6 values per control,
  Linear(98, C*6), and a sigmoid maps it to the unit range of rigfit_trainer.params (the thesis's head
  was unbounded and relied on its search-space penalty Upsilon). `logits()` exposes the pre-sigmoid
  values so the method can keep that penalty on them.

Decoder (3.5.3: seven "fractionally-strided" convolutions, 4x4 kernels, stride 2, padding 1, the first
stride 1 and padding 0; the thesis gives no channel counts, so they follow DCGAN's generator, halving
as the image doubles, with base width `base` = 16):

    (B, C*6, 1, 1) -ConvT(4,1,0)-> (B, 32b, 4, 4) -> (B, 16b, 8, 8) -> (B, 8b, 16, 16) -> (B, 4b, 32, 32)
                   -> (B, 2b, 64, 64) -> (B, b, 128, 128) -ConvT(4,2,1)-> (B, 1, 256, 256) - sigmoid
  (size out = (in - 1) * stride - 2 * padding + 4: 1 -> 4, then 4 -> 8 -> ... -> 256, six doublings.)
  Batch norm + ReLU between layers, EXCEPT after the first: the method trains on one sample per step, so
  batch norm is instance norm there, and with bias-free layers normalising the first 4x4 map makes the
  whole decoder invariant to the scale of its input (F(a*t) == F(t) for a > 0); the first layer instead
  has a bias and only a ReLU, which keeps the image a function of t's magnitude.

Decoder.forward(t, base) is the `residual` extension of the method (not the thesis): base + 2 (y - 1/2).

`width` scales every channel count of both networks (stem, growth rate, decoder base; at least 1 each);
1.0 is the faithful default, smaller is faster.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

BLOCKS = (4, 8, 16, 12)  # dense layers per block (Table 3.2)
GROWTH, STEM, BN_SIZE, COMPRESSION = 4, 64, 4, 0.5  # see the docstring: Linear(98, .) implies k = 4
DECODER_BASE = 16
IMAGE = 256  # the decoder's output side; the encoder's expected input side


def _scaled(n: int, width: float) -> int:
    return max(1, int(round(n * width)))


class DenseLayer(nn.Module):
    """BN-ReLU-Conv1x1 (to bn_size*k) - BN-ReLU-Conv3x3 (to k); output concatenated to the input.
    (B, c_in, H, W) -> (B, c_in + k, H, W)."""

    def __init__(self, c_in: int, growth: int, bn_size: int = BN_SIZE):
        super().__init__()
        self.norm1, self.conv1 = nn.BatchNorm2d(c_in), nn.Conv2d(c_in, bn_size * growth, 1, 1, 0, bias=False)
        self.norm2 = nn.BatchNorm2d(bn_size * growth)
        self.conv2 = nn.Conv2d(bn_size * growth, growth, 3, 1, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.relu(self.norm1(x)))  # (B, bn_size*k, H, W)
        h = self.conv2(F.relu(self.norm2(h)))  # (B, k, H, W)
        return torch.cat([x, h], 1)  # (B, c_in + k, H, W)


class DenseBlock(nn.Sequential):
    """n dense layers: (B, c_in, H, W) -> (B, c_in + n*k, H, W)."""

    def __init__(self, n: int, c_in: int, growth: int):
        super().__init__(*[DenseLayer(c_in + i * growth, growth) for i in range(n)])
        self.c_out = c_in + n * growth


class Transition(nn.Sequential):
    """BN-ReLU-Conv1x1 (compress) - AvgPool 2x2: (B, c_in, H, W) -> (B, c_out, H/2, W/2)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__(nn.BatchNorm2d(c_in), nn.ReLU(inplace=True), nn.Conv2d(c_in, c_out, 1, 1, 0, bias=False),
                         nn.AvgPool2d(2, 2, 0))


class Encoder(nn.Module):
    """DenseNet encoder (Table 3.2), 1-channel image -> C*6 unit-range transform values.

    Contract: forward((B, 1, H, W) float in [0, 1]) -> (B, C*6) in (0, 1) (H = W = 256 is what it was
    designed for; the adaptive pool accepts any size >= 32). `logits` returns the pre-sigmoid values.
    `block_channels` lists (in, out) channels of each dense block, for checking against Table 3.2.
    """

    def __init__(self, controls: int, width: float = 1.0, blocks: tuple[int, ...] = BLOCKS):
        super().__init__()
        if controls < 1:
            raise ValueError("the encoder needs at least one control")
        k, c = _scaled(GROWTH, width), _scaled(STEM, width)
        self.controls, self.growth = controls, k
        self.stem = nn.Sequential(nn.Conv2d(1, c, 7, 2, 3, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
                                  nn.MaxPool2d(3, 2, 1))
        layers, self.block_channels = [], []
        for i, n in enumerate(blocks):
            block = DenseBlock(n, c, k)
            layers.append(block)
            self.block_channels.append((c, block.c_out))
            c = block.c_out
            if i < len(blocks) - 1:
                layers.append(Transition(c, int(c * COMPRESSION)))
                c = int(c * COMPRESSION)
        self.features = nn.Sequential(*layers, nn.BatchNorm2d(c), nn.ReLU(inplace=True))
        self.features_out = c  # 98 at width 1
        self.head = nn.Linear(c, controls * 6)
        for m in self.modules():  # torchvision DenseNet's init
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)
        nn.init.constant_(self.head.bias, 0)

    def start_at(self, u0: torch.Tensor, weight_scale: float = 0.1) -> None:
        """Make the untrained encoder output about u0 ((C*6,) in (0, 1)) for any image: head bias =
        logit(u0), head weights shrunk by weight_scale (so the first render is near the start pose)."""
        u0 = u0.reshape(-1).clamp(1e-3, 1 - 1e-3)
        with torch.no_grad():
            self.head.bias.copy_(torch.log(u0 / (1 - u0)))
            self.head.weight.mul_(weight_scale)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) -> (B, C*6) pre-sigmoid values."""
        h = self.features(self.stem(x))  # (B, 98, H/32, W/32)
        h = F.adaptive_avg_pool2d(h, 1).flatten(1)  # (B, 98)
        return self.head(h)  # (B, C*6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(x))  # (B, C*6)


class Decoder(nn.Module):
    """Seven transposed convolutions imitating Blender: (B, C*6) in [0, 1] -> (B, 1, 256, 256) in (0, 1).

    Contract: forward(t) for t of shape (B, n_in) gives the decoder's image F of the prepared render of t.
    """

    def __init__(self, controls: int, width: float = 1.0, base: int = DECODER_BASE):
        super().__init__()
        b = _scaled(base, width)
        chans = [controls * 6] + [b * 2 ** i for i in range(5, -1, -1)] + [1]  # n, 32b, 16b, 8b, 4b, 2b, b, 1
        layers: list[nn.Module] = [nn.ConvTranspose2d(chans[0], chans[1], 4, 1, 0, bias=True), nn.ReLU(inplace=True)]
        for i in range(1, 7):
            layers.append(nn.ConvTranspose2d(chans[i], chans[i + 1], 4, 2, 1, bias=(i == 6)))
            if i < 6:
                layers += [nn.BatchNorm2d(chans[i + 1]), nn.ReLU(inplace=True)]
        self.net = nn.Sequential(*layers)
        self.n_in, self.channels = chans[0], chans

    def make_residual(self) -> None:
        """Zero the last layer so that forward(t, base) starts out as exactly `base` (an extension)."""
        with torch.no_grad():
            self.net[-1].weight.zero_()
            self.net[-1].bias.zero_()

    def forward(self, t: torch.Tensor, base: torch.Tensor | None = None) -> torch.Tensor:
        """t (B, C*6) -> (B, 1, 256, 256): sigmoid(net(t)); with base (1, 1, 256, 256) the residual form
        base + 2 * (sigmoid(net(t)) - 0.5) (NOT the thesis: it learns changes from a known render)."""
        x = t.reshape(t.shape[0], self.n_in, 1, 1)  # (B, C*6, 1, 1)
        y = torch.sigmoid(self.net(x))  # (B, 1, 256, 256)
        return y if base is None else base + 2 * (y - 0.5)


def encoder_loss(T: torch.Tensor, Fi: torch.Tensor, R: torch.Tensor, t1: torch.Tensor, t2: torch.Tensor,
                 z2: torch.Tensor | None = None, z_max: float = 5.0) -> tuple[torch.Tensor, dict]:
    """Thesis eq. 24-25: (sum |T - (F + R)/2|)^2 + sum |t1 - t2| + Upsilon(t2).

    T, Fi, R: (B, 1, H, W) target, decoder image, prepared Blender render (R carries no gradient);
    t1: (B, n) previous iteration's encoding (detached); t2: (B, n) this one. Upsilon is the distance
    outside the search space: t2 is sigmoid-bounded to it, so it is applied to the pre-sigmoid z2 beyond
    +-z_max (sigmoid 0.0067 .. 0.9933), which keeps the sigmoid out of saturation. Summed over the batch.
    Returns (loss, {"image": ..., "step": ..., "penalty": ...} as floats).
    """
    image = (T - (Fi + R) / 2).abs().flatten(1).sum(1)  # (B,)
    step = (t1 - t2).abs().sum(1)  # (B,)
    penalty = (z2.abs() - z_max).clamp(min=0).sum(1) if z2 is not None else torch.zeros_like(step)  # (B,)
    loss = (image ** 2 + step + penalty).sum()
    with torch.no_grad():
        parts = {"image": float(image.sum()), "step": float(step.sum()), "penalty": float(penalty.sum())}
    return loss, parts


def decoder_loss(Fi: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Thesis eq. 22-23: sum (2 (F - R))^2 over pixels (and the batch). Fi, R: (B, 1, H, W)."""
    return ((2 * (Fi - R)) ** 2).sum()

