"""CDS-MVSNet in PyTorch, module for module as the spec describes it.

Module and parameter names follow the published checkpoints so that their ``state_dict`` loads with
``strict=True`` once the DataParallel ``module.`` prefix is removed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

DEFAULT_TEMPERATURE = 0.01


# ----------------------------------------------------------------------------------------------
# Building blocks
# ----------------------------------------------------------------------------------------------


class ConvBnReLU(nn.Module):
    """Conv2d (no bias) -> BatchNorm2d -> ReLU."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, pad: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride=stride, padding=pad, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


class ConvBnReLU3D(nn.Module):
    """Conv3d (no bias) -> BatchNorm3d -> ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.bn = nn.BatchNorm3d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


class DeconvBnReLU3D(nn.Module):
    """ConvTranspose3d (stride 2, no bias) -> BatchNorm3d -> ReLU."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv = nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=False)
        self.bn = nn.BatchNorm3d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


def direction_field(epipole: torch.Tensor, height: int, width: int, level: int) -> torch.Tensor:
    """Unit directions from the epipole to every pixel of a pyramid level.

    ``epipole`` is ``[N, 3]`` homogeneous half-resolution coordinates ``(x, y, w)``: ``w = 1`` for a
    finite epipole (then this is exactly ``u = x - ex / 2^l``, normalised with ``n + 1e-6``) and
    ``w = 0`` with a unit ``(x, y)`` for an epipole at infinity (a constant, parallel field).
    Returns ``[N, 2, H, W]``.
    """
    scale = float(2**level)
    dtype = epipole.dtype
    xs = torch.arange(width, dtype=dtype, device=epipole.device).view(1, 1, width)
    ys = torch.arange(height, dtype=dtype, device=epipole.device).view(1, height, 1)
    ex = (epipole[:, 0] / scale).view(-1, 1, 1)
    ey = (epipole[:, 1] / scale).view(-1, 1, 1)
    ew = epipole[:, 2].view(-1, 1, 1)
    u = xs * ew - ex
    v = ys * ew - ey
    n = torch.sqrt(u * u + v * v)
    u = u / (n + 1e-6)
    v = v / (n + 1e-6)
    return torch.stack([u, v], dim=1)


class DynamicConv(nn.Module):
    """Dynamic convolution whose kernel size is chosen per pixel from learnable normal curvatures."""

    def __init__(self, cin: int, cout: int, kernel_sizes: tuple[int, ...], bias: bool = False) -> None:
        super().__init__()
        self.kernel_sizes = tuple(kernel_sizes)
        k = len(kernel_sizes)
        self.att_convs = nn.ModuleList(
            [nn.Conv2d(cin, 3, ks, padding=(ks - 1) // 2, bias=False) for ks in kernel_sizes]
        )
        self.convs = nn.ModuleList(
            [nn.Conv2d(cin, cout, ks, padding=(ks - 1) // 2, bias=bias) for ks in kernel_sizes]
        )
        self.att_weights = nn.Sequential(
            nn.Conv2d(k, 4, 1, bias=False), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, k, 1, bias=False)
        )

    def forward(
        self, x: torch.Tensor, dirs: torch.Tensor, temperature: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        u = dirs[:, 0:1]
        v = dirs[:, 1:2]
        uu, uv2, vv = u * u, 2.0 * u * v, v * v
        curvs = []
        for att in self.att_convs:
            a = att(x)
            curvs.append(a[:, 0:1] * uu + a[:, 1:2] * uv2 + a[:, 2:3] * vv)
        curv = torch.cat(curvs, dim=1)
        weights = F.softmax(self.att_weights(curv) / temperature, dim=1)
        out = None
        for i, conv in enumerate(self.convs):
            term = weights[:, i : i + 1] * conv(x)
            out = term if out is None else out + term
        nc = (weights * curv).sum(dim=1, keepdim=True)
        assert out is not None
        return out, nc


class DynBlock(nn.Module):
    """Dynamic convolution -> InstanceNorm2d -> LeakyReLU(0.1)."""

    def __init__(self, cin: int, cout: int, kernel_sizes: tuple[int, ...]) -> None:
        super().__init__()
        self.conv = DynamicConv(cin, cout, kernel_sizes)

    def forward(
        self, x: torch.Tensor, dirs: torch.Tensor, temperature: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        y, nc = self.conv(x, dirs, temperature)
        return F.leaky_relu(F.instance_norm(y), 0.1), nc


class ConvBlock(nn.Module):
    """Conv2d (no bias) -> InstanceNorm2d -> LeakyReLU(0.1)."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride=stride, padding=(kernel - 1) // 2, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(F.instance_norm(self.conv(x)), 0.1)


# ----------------------------------------------------------------------------------------------
# Feature network
# ----------------------------------------------------------------------------------------------


@dataclass
class FeatureOutput:
    """Per stage (coarse to fine): features, |NC| of the out layer, mean NC^2 of the level's layers."""

    features: list[torch.Tensor] = field(default_factory=list)
    curvatures: list[torch.Tensor] = field(default_factory=list)
    nc_reg: list[torch.Tensor] = field(default_factory=list)


class FeatureNet(nn.Module):
    """Curvature-guided feature pyramid on the half-resolution image."""

    def __init__(self, base: int = 8) -> None:
        super().__init__()
        b = base
        self.conv00 = DynBlock(3, b, (3, 7, 11))
        self.conv01 = DynBlock(b, b, (3, 5, 7))
        self.downsample1 = ConvBlock(b, 2 * b, 3, stride=2)
        self.conv10 = DynBlock(2 * b, 2 * b, (3, 5))
        self.conv11 = DynBlock(2 * b, 2 * b, (3, 5))
        self.downsample2 = ConvBlock(2 * b, 4 * b, 3, stride=2)
        self.conv20 = DynBlock(4 * b, 4 * b, (1, 3))
        self.conv21 = DynBlock(4 * b, 4 * b, (1, 3))
        self.out1 = DynamicConv(4 * b, 4 * b, (1, 3), bias=True)
        self.inner1 = ConvBlock(6 * b, 2 * b, 1)
        self.out2 = DynamicConv(2 * b, 2 * b, (1, 3), bias=True)
        self.inner2 = ConvBlock(3 * b, b, 1)
        self.out3 = DynamicConv(b, b, (1, 3), bias=True)
        self.channels = (4 * b, 2 * b, b)

    def forward(self, image: torch.Tensor, epipole: torch.Tensor, temperature: float) -> FeatureOutput:
        h, w = image.shape[-2:]
        d0 = direction_field(epipole, h, w, 0)
        d1 = direction_field(epipole, (h + 1) // 2, (w + 1) // 2, 1)
        d2 = direction_field(epipole, (h + 3) // 4, (w + 3) // 4, 2)
        t = temperature

        x, nc00 = self.conv00(image, d0, t)
        c01, nc01 = self.conv01(x, d0, t)
        x = self.downsample1(c01)
        x, nc10 = self.conv10(x, d1, t)
        c11, nc11 = self.conv11(x, d1, t)
        x = self.downsample2(c11)
        x, nc20 = self.conv20(x, d2, t)
        c21, nc21 = self.conv21(x, d2, t)

        f1, nco1 = self.out1(c21, d2, t)
        f1 = torch.tanh(F.instance_norm(f1))
        x = self.inner1(torch.cat([F.interpolate(c21, scale_factor=2.0, mode="nearest"), c11], dim=1))
        f2, nco2 = self.out2(x, d1, t)
        f2 = torch.tanh(F.instance_norm(f2))
        x = self.inner2(torch.cat([F.interpolate(f2, scale_factor=2.0, mode="nearest"), c01], dim=1))
        f3, nco3 = self.out3(x, d0, t)
        f3 = torch.tanh(F.instance_norm(f3))

        def reg(*ncs: torch.Tensor) -> torch.Tensor:
            return torch.stack([(n**2).mean() for n in ncs]).mean()

        return FeatureOutput(
            features=[f1, f2, f3],
            curvatures=[nco1.abs(), nco2.abs(), nco3.abs()],
            nc_reg=[reg(nc20, nc21, nco1), reg(nc10, nc11, nco2), reg(nc00, nc01, nco3)],
        )


# ----------------------------------------------------------------------------------------------
# Cascade stage: visibility-weighted aggregation and cost regularisation
# ----------------------------------------------------------------------------------------------


def make_vis_net() -> nn.Sequential:
    """``Vis_s``: three ConvBnReLU then a 1x1 convolution with bias; sigmoid applied by the caller."""
    return nn.Sequential(ConvBnReLU(2, 16), ConvBnReLU(16, 16), ConvBnReLU(16, 16), nn.Conv2d(16, 1, 1))


class StageNet(nn.Module):
    """Holds the three per-stage visibility networks (``stage_net.vis.{0,1,2}``)."""

    def __init__(self) -> None:
        super().__init__()
        self.vis = nn.ModuleList([make_vis_net() for _ in range(3)])

    def pair(
        self, stage: int, ref_feature: torch.Tensor, warped: torch.Tensor, ref_curvature: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One source view: returns (prod * vis, vis, sim).

        ``ref_feature [N,C,H,W]``, ``warped [N,C,D,H,W]``, ``ref_curvature [N,1,H,W]``.
        """
        prod = ref_feature.unsqueeze(2) * warped
        sim = prod.sum(dim=1)
        logp = F.log_softmax(sim, dim=1)
        entropy = -(logp.exp() * logp).sum(dim=1, keepdim=True)
        vis = torch.sigmoid(self.vis[stage](torch.cat([entropy, ref_curvature], dim=1)))
        return prod * vis.unsqueeze(2), vis, sim


class CostRegNet(nn.Module):
    """The stage's 3D U-Net; returns logits ``[N, D, H, W]``."""

    def __init__(self, cin: int, base: int = 8) -> None:
        super().__init__()
        b = base
        self.conv0 = ConvBnReLU3D(cin, b)
        self.conv1 = ConvBnReLU3D(b, 2 * b, stride=2)
        self.conv2 = ConvBnReLU3D(2 * b, 2 * b)
        self.conv3 = ConvBnReLU3D(2 * b, 4 * b, stride=2)
        self.conv4 = ConvBnReLU3D(4 * b, 4 * b)
        self.conv5 = ConvBnReLU3D(4 * b, 8 * b, stride=2)
        self.conv6 = ConvBnReLU3D(8 * b, 8 * b)
        self.conv7 = DeconvBnReLU3D(8 * b, 4 * b)
        self.conv9 = DeconvBnReLU3D(4 * b, 2 * b)
        self.conv11 = DeconvBnReLU3D(2 * b, b)
        self.prob = nn.Conv3d(b, 1, 3, padding=1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c0 = self.conv0(x)
        c2 = self.conv2(self.conv1(c0))
        c4 = self.conv4(self.conv3(c2))
        x = self.conv6(self.conv5(c4))
        x = c4 + self.conv7(x)
        x = c2 + self.conv9(x)
        x = c0 + self.conv11(x)
        return self.prob(x).squeeze(1)


def depth_and_confidence(
    logits: torch.Tensor, hypotheses: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Soft-argmax depth, the four-hypothesis confidence, and the probability volume."""
    prob = F.softmax(logits, dim=1)
    depth = (prob * hypotheses).sum(dim=1)
    d = prob.shape[1]
    ks = torch.arange(d, dtype=prob.dtype, device=prob.device).view(1, d, 1, 1)
    index = torch.floor((prob * ks).sum(dim=1, keepdim=True)).clamp(0, d - 1).long()
    # sum of P over j-1 .. j+2 (out-of-range hypotheses count 0)
    padded = F.pad(prob, (0, 0, 0, 0, 1, 2))
    window = padded[:, 0:d] + padded[:, 1 : d + 1] + padded[:, 2 : d + 2] + padded[:, 3 : d + 3]
    confidence = torch.gather(window, 1, index).squeeze(1)
    return depth, confidence, prob


# ----------------------------------------------------------------------------------------------
# Refinement
# ----------------------------------------------------------------------------------------------


class RefineNet(nn.Module):
    """Upsamples the stage-3 depth to full resolution guided by the image."""

    def __init__(self) -> None:
        super().__init__()
        self.conv0 = ConvBnReLU(3, 8)
        self.conv1 = ConvBnReLU(1, 8)
        self.conv2 = ConvBnReLU(8, 8)
        self.deconv = nn.ConvTranspose2d(8, 8, 3, stride=2, padding=1, output_padding=1, bias=False)
        self.bn = nn.BatchNorm2d(8)
        self.conv3 = ConvBnReLU(16, 8)
        self.res = nn.Conv2d(8, 1, 3, padding=1, bias=False)

    def forward(
        self,
        image: torch.Tensor,
        depth: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        interval: torch.Tensor,
    ) -> torch.Tensor:
        """``image [N,3,H,W]``, ``depth [N,H/2,W/2]``, range tensors ``[N]``; returns ``[N,H,W]``."""
        iv = interval.view(-1, 1, 1, 1)
        dmin = depth_min.view(-1, 1, 1, 1) / iv
        dmax = depth_max.view(-1, 1, 1, 1) / iv
        d0 = depth.unsqueeze(1) / iv
        n = (d0 - dmin) / (dmax - dmin) * 10.0
        a = self.conv0(image)
        b = F.relu(self.bn(self.deconv(self.conv2(self.conv1(n)))))
        res = self.res(self.conv3(torch.cat([b, a], dim=1)))
        up = F.interpolate(n, scale_factor=2.0, mode="bilinear", align_corners=True)
        return (((up + res) / 10.0 * (dmax - dmin) + dmin) * iv).squeeze(1)


# ----------------------------------------------------------------------------------------------
# The whole network
# ----------------------------------------------------------------------------------------------


@dataclass
class CascadeConfig:
    ndepths: tuple[int, int, int] = (48, 32, 8)
    ratios: tuple[float, float, float] = (4.0, 1.5, 0.75)
    temperature: float = DEFAULT_TEMPERATURE


class CDSMVSNet(nn.Module):
    """Container whose attribute names match the published checkpoints."""

    def __init__(self) -> None:
        super().__init__()
        self.feature = FeatureNet(8)
        self.stage_net = StageNet()
        self.cost_regularization = nn.ModuleList([CostRegNet(c) for c in self.feature.channels])
        self.refine_network = RefineNet()


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
