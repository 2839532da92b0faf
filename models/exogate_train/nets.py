"""The four architectures of the paper's appendix (METHOD.md table), adapting to channels and
window length."""

from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.nn.utils import parametrize
from torch.nn.utils.parametrizations import spectral_norm


# ---------------------------------------------------------------------------------------------
# convolutions with explicit zero padding: the same function as Conv1d(padding=p) /
# ConvTranspose1d(padding=p), but oneDNN's padded kernels are several times slower on CPU here.


class PadConv1d(nn.Conv1d):
    def __init__(self, cin, cout, kernel, stride=1, padding=0, **kw):
        super().__init__(cin, cout, kernel, stride=stride, padding=0, **kw)
        self.pad = padding

    def forward(self, x):
        if self.pad:
            x = F.pad(x, (self.pad, self.pad))
        return F.conv1d(x, self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


class CropConvTranspose1d(nn.ConvTranspose1d):
    def __init__(self, cin, cout, kernel, stride=1, padding=0, output_padding=0, **kw):
        super().__init__(cin, cout, kernel, stride=stride, padding=0, output_padding=output_padding, **kw)
        self.crop = padding

    def forward(self, x):
        y = F.conv_transpose1d(x, self.weight, self.bias, self.stride, 0, self.output_padding, self.groups,
                               self.dilation)
        if self.crop:
            y = y[..., self.crop:y.shape[-1] - self.crop]
        return y


# ---------------------------------------------------------------------------------------------
# Ensemble of causal dilated TCNs


def tcn_kernel_for(window: int, kernel: int, dilations: list[int]) -> int:
    """Kernel size so that the receptive field 1 + (k-1)*sum(d) does not exceed the window."""
    s = sum(dilations)
    kmax = (window - 1) // s + 1
    return max(2, min(kernel, kmax))


class TCNBranch(nn.Module):
    """Causal dilated TCN: per layer Conv1d (left padding only) -> ReLU -> BatchNorm1d; a linear
    head on the last time step. The branch only computes the time steps its last output depends on
    (the receptive field), with zero left padding where a layer's causal padding would reach: the
    output at the last sample is exactly that of the fully padded network."""

    def __init__(self, channels: int, heads: int, filters: int, kernel: int, dilations: list[int], tanh: bool):
        super().__init__()
        self.kernel = kernel
        self.dilations = list(dilations)
        self.convs = nn.ModuleList()
        self.norms = nn.ModuleList()
        c = channels
        for d in dilations:
            self.convs.append(nn.Conv1d(c, filters, kernel, dilation=d))
            self.norms.append(nn.BatchNorm1d(filters))
            c = filters
        self.head = nn.Linear(filters, heads)
        self.tanh = tanh
        # time steps each layer's input must hold for one output at the last sample
        need = [1]
        for d in reversed(self.dilations):
            need.append(need[-1] + (kernel - 1) * d)
        self.need = list(reversed(need))  # need[l] = input length of layer l; need[-1] = 1
        self.receptive_field = self.need[0]

    def forward(self, x: torch.Tensor, full: bool = False) -> torch.Tensor:
        w = x.shape[-1]  # real time steps: 0..w-1; causal padding supplies zeros before 0
        for li, (conv, bn) in enumerate(zip(self.convs, self.norms)):
            pad = (self.kernel - 1) * conv.dilation[0]
            if full:
                x = F.pad(x, (pad, 0))
            else:
                n = self.need[li]
                L = min(x.shape[-1], w)  # positions before time 0 are not real: padding zeros instead
                x = x[..., x.shape[-1] - min(L, n):]
                if L < n:
                    x = F.pad(x, (n - L, 0))
            x = bn(F.relu(conv(x)))
        y = self.head(x[..., -1])
        return torch.tanh(y) if self.tanh else y


class Ensemble(nn.Module):
    """n_branches independent TCN branches; output `branches` [batch, n_branches, heads]."""

    def __init__(self, channels: int, window: int, heads: int, tanh: bool, n_branches: int = 7,
                 filters: int = 30, kernel: int = 20, dilations=(1, 2, 4)):
        super().__init__()
        self.channels, self.window, self.heads = channels, window, heads
        self.branches = nn.ModuleList(
            TCNBranch(channels, heads, filters, kernel, list(dilations), tanh) for _ in range(n_branches)
        )

    def forward(self, window: torch.Tensor, full: bool = False) -> torch.Tensor:
        return torch.stack([b(window, full=full) for b in self.branches], dim=1)


# ---------------------------------------------------------------------------------------------
# Convolutional autoencoder


def ae_strides(window: int, latent_steps: int, layers: int = 3) -> list[int]:
    """Strides (last layer 1) with ceil-division lengths so that window -> latent_steps exactly if
    possible (175 -> 35 -> 7 -> 7 with strides 5, 5, 1); else the closest, balanced."""
    best = None
    for s1 in range(1, window + 1):
        l1 = math.ceil(window / s1)
        for s2 in range(1, s1 + 1):
            l2 = math.ceil(l1 / s2)
            key = (abs(l2 - latent_steps), s1 - s2, -s1)
            if best is None or key < best[0]:
                best = (key, [s1, s2])
            if l2 < latent_steps:
                break
    strides = best[1]
    return strides + [1] * (layers - 2)


class ConvAE(nn.Module):
    """Encoder Conv1d C->19->24->latent_channels (kernels 15, 17, 19, stride 5, 5, 1 at 175 samples),
    each conv -> ReLU -> BatchNorm1d; mirror decoder ConvTranspose1d (kernels 19, 17, 15), the last
    one linear. Latent [batch, latent_channels * latent_steps] flattened channel-major."""

    def __init__(self, channels: int, window: int, hidden=(19, 24), latent_channels: int = 4,
                 kernels=(15, 17, 19), latent_steps: int = 7, strides=None):
        super().__init__()
        self.channels, self.window = channels, window
        chans = [channels, *hidden, latent_channels]
        kernels = list(kernels)
        strides = list(strides) if strides else ae_strides(window, latent_steps, len(kernels))
        self.strides = strides
        self.enc = nn.ModuleList()
        lengths = [window]
        for i, (k, s) in enumerate(zip(kernels, strides)):
            self.enc.append(nn.Sequential(PadConv1d(chans[i], chans[i + 1], k, stride=s, padding=k // 2),
                                          nn.ReLU(), nn.BatchNorm1d(chans[i + 1])))
            lengths.append((lengths[-1] + 2 * (k // 2) - k) // s + 1)
        self.lengths = lengths
        self.latent_steps = lengths[-1]
        self.latent_dim = latent_channels * lengths[-1]
        self.dec = nn.ModuleList()
        n = len(kernels)
        for j in range(n):
            i = n - 1 - j  # mirror of encoder layer i
            k, s = kernels[i], strides[i]
            lin, lout = lengths[i + 1], lengths[i]
            op = lout - ((lin - 1) * s - 2 * (k // 2) + k)
            assert 0 <= op < max(s, 1) or (s == 1 and op == 0), (lin, lout, k, s, op)
            conv = CropConvTranspose1d(chans[i + 1], chans[i], k, stride=s, padding=k // 2, output_padding=op)
            if j < n - 1:
                self.dec.append(nn.Sequential(conv, nn.ReLU(), nn.BatchNorm1d(chans[i])))
            else:
                self.dec.append(nn.Sequential(conv))

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.enc:
            x = layer(x)
        return x

    def forward(self, window: torch.Tensor):
        z = self.encode(window)
        y = z
        for layer in self.dec:
            y = layer(y)
        return z.flatten(1), y


# ---------------------------------------------------------------------------------------------
# GAN


class Generator(nn.Module):
    """ConvTranspose1d 10->10->12->C, kernel 3, LeakyReLU(0.2) between, from a latent of
    latent_channels x latent_steps (10 x 35 at 175 samples); the time axis is upsampled to the
    window (linear interpolation, x5 at 175 samples) after the first layer."""

    def __init__(self, channels: int, window: int, latent_channels: int = 10, hidden=(10, 12),
                 kernel: int = 3, latent_steps: int = 35, slope: float = 0.2):
        super().__init__()
        self.latent_channels, self.latent_steps, self.window = latent_channels, latent_steps, window
        chans = [latent_channels, *hidden, channels]
        self.layers = nn.ModuleList(
            CropConvTranspose1d(chans[i], chans[i + 1], kernel, padding=kernel // 2) for i in range(len(chans) - 1)
        )
        self.slope = slope

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = z
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i == 0:
                x = F.interpolate(x, size=self.window, mode="linear", align_corners=False)
            if i < len(self.layers) - 1:
                x = F.leaky_relu(x, self.slope)
        return x


class Discriminator(nn.Module):
    """Conv1d C->30->30 with spectral norm, kernel 5 (stride 2), ReLU, dropout 0.2, then a
    spectral-normed linear layer on the flattened features; logit out (sigmoid in `DOutput`)."""

    def __init__(self, channels: int, window: int, hidden=(30, 30), kernel: int = 5, stride: int = 2,
                 dropout: float = 0.2):
        super().__init__()
        layers = []
        c, L = channels, window
        for h in hidden:
            layers += [spectral_norm(PadConv1d(c, h, kernel, stride=stride, padding=kernel // 2)), nn.ReLU(),
                       nn.Dropout(dropout)]
            c, L = h, (L + 2 * (kernel // 2) - kernel) // stride + 1
        self.features = nn.Sequential(*layers)
        self.out = spectral_norm(nn.Linear(c * L, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.features(x).flatten(1))


# ---------------------------------------------------------------------------------------------
# export wrappers (the ONNX graphs)


class EnsembleExport(nn.Module):
    def __init__(self, m: Ensemble):
        super().__init__()
        self.m = m

    def forward(self, window):
        return self.m(window)


class AEExport(nn.Module):
    def __init__(self, m: ConvAE):
        super().__init__()
        self.m = m

    def forward(self, window):
        return self.m(window)


class DOutput(nn.Module):
    """d = sigmoid(D(window)), spectral norm baked into plain weights."""

    def __init__(self, d: Discriminator):
        super().__init__()
        d = copy.deepcopy(d).eval()
        for mod in d.modules():
            if parametrize.is_parametrized(mod, "weight"):
                parametrize.remove_parametrizations(mod, "weight", leave_parametrized=True)
        self.d = d

    def forward(self, window):
        return torch.sigmoid(self.d(window))


class WindowStats(nn.Module):
    """The `baseline-lof` network: per channel the mean over time, then per channel the population
    std (ddof 0), of the standardised window: `features` [batch, 2 C] (`judge.window_stats`)."""

    def forward(self, window):
        mean = window.mean(dim=2)
        std = torch.sqrt(((window - mean[:, :, None]) ** 2).mean(dim=2))
        return torch.cat([mean, std], dim=1)
