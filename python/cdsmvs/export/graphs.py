"""The graphs the engine's ONNX backend runs: the model's maths arranged for ONNX Runtime on the
CPU (merged convolutions, written-out softmax, two-level instance norm, a shared reference stem),
and the whole-module wrappers the tests compare them against."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..model import CDSMVSNet, CostRegNet, DynamicConv, direction_field
from .fold import bn_fold


class FeatureGraph(nn.Module):
    def __init__(self, model: CDSMVSNet, temperature: float) -> None:
        super().__init__()
        self.feature = model.feature
        self.temperature = temperature

    def forward(self, image: torch.Tensor, epipole: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.feature(image, epipole, self.temperature)
        f, c = out.features, out.curvatures
        return f[0], c[0], f[1], c[1], f[2], c[2]


def _direction_products(epipole: torch.Tensor, height: int, width: int, level: int) -> torch.Tensor:
    """``cat(u*u, 2*u*v, v*v)`` of the level's direction field, ``[N, 3, H, W]``."""
    d = direction_field(epipole, height, width, level)
    u, v = d[:, 0:1], d[:, 1:2]
    return torch.cat([u * u, 2.0 * u * v, v * v], dim=1)


class FastDynamicConv(nn.Module):
    """:class:`DynamicConv` with each kernel size's attention and feature convolutions merged.

    ``convs[k]`` and ``att_convs[k]`` read the same input with the same kernel, so one convolution
    with ``3 + cout`` outputs computes both (ONNX Runtime pads output channels to blocks of 16, so
    the 3-channel attention convolution alone costs as much as the feature one). The softmax over
    the K kernels at temperature ``T`` is written out per pixel (ONNX Runtime's channel-axis softmax
    transposes the whole tensor twice), with ``1/T`` folded into the last 1x1 convolution.
    """

    def __init__(self, dc: DynamicConv, temperature: float) -> None:
        super().__init__()
        self.k = len(dc.kernel_sizes)
        self.cout = dc.convs[0].out_channels
        self.merged = nn.ModuleList()
        for att, conv in zip(dc.att_convs, dc.convs, strict=True):
            ks = conv.kernel_size[0]
            m = nn.Conv2d(conv.in_channels, 3 + self.cout, ks, padding=(ks - 1) // 2, bias=True)
            with torch.no_grad():
                m.weight.copy_(torch.cat([att.weight, conv.weight], dim=0))
                bias = torch.zeros(3 + self.cout)
                if conv.bias is not None:
                    bias[3:] = conv.bias
                m.bias.copy_(bias)
            self.merged.append(m)
        first, bn, _, last = dc.att_weights
        scale, shift = bn_fold(bn)
        self.hidden = nn.Conv2d(self.k, 4, 1, bias=True)
        with torch.no_grad():
            self.hidden.weight.copy_(first.weight * scale.view(4, 1, 1, 1))
            self.hidden.bias.copy_(shift)
        w = last.weight.detach() / temperature  # [K, 4, 1, 1]
        if self.k == 2:
            # softmax of two logits: w0 = sigmoid(l0 - l1)
            w = w[0:1] - w[1:2]
        self.logits = nn.Conv2d(4, w.shape[0], 1, bias=False)
        with torch.no_grad():
            self.logits.weight.copy_(w)

    def branches(self, x: torch.Tensor, dirs: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Per kernel: curvature ``[N,1,H,W]`` and feature branch ``[N,cout,H,W]``.

        ``x`` may have batch 1 against ``dirs`` of batch N (a shared input): the curvatures broadcast.
        """
        curvs, outs = [], []
        for m in self.merged:
            a, o = torch.split(m(x), [3, self.cout], dim=1)
            curvs.append((a * dirs).sum(dim=1, keepdim=True))
            outs.append(o)
        return curvs, outs

    def weights(self, curv: torch.Tensor) -> list[torch.Tensor]:
        """The K softmax weights ``[N,1,H,W]`` of the curvatures ``[N,K,H,W]``."""
        z = self.logits(torch.relu(self.hidden(curv)))
        if self.k == 2:
            w0 = torch.sigmoid(z)
            return [w0, torch.sigmoid(-z)]
        e = torch.exp(z - z.amax(dim=1, keepdim=True))
        w = e / e.sum(dim=1, keepdim=True)
        return list(torch.split(w, 1, dim=1))

    def forward(self, x: torch.Tensor, dirs: torch.Tensor, with_nc: bool = False) -> tuple[torch.Tensor, ...]:
        curvs, outs = self.branches(x, dirs)
        ws = self.weights(torch.cat(curvs, dim=1))
        out = ws[0] * outs[0]
        for w, o in zip(ws[1:], outs[1:], strict=True):
            out = out + w * o
        if not with_nc:
            return (out,)
        nc = ws[0] * curvs[0]
        for w, c in zip(ws[1:], curvs[1:], strict=True):
            nc = nc + w * c
        return out, nc


def _instance_norm(x: torch.Tensor) -> torch.Tensor:
    """``F.instance_norm(x)`` (no affine, eps 1e-5) with torch's accuracy on large maps.

    ONNX Runtime's InstanceNormalization sums a whole plane in float32 lanes: at 768x576 its
    statistics are ~40x less accurate than torch's, and at temperature 0.01 the dynamic
    convolutions amplify that into different kernel choices. Row means, then the mean of the rows
    (two short sums), and a centred second pass keep the error at torch's level.
    """
    mean = x.mean(dim=3, keepdim=True).mean(dim=2, keepdim=True)
    xc = x - mean
    var = (xc * xc).mean(dim=3, keepdim=True).mean(dim=2, keepdim=True)
    return xc / torch.sqrt(var + 1e-5)


def _block(y: torch.Tensor) -> torch.Tensor:
    return F.leaky_relu(_instance_norm(y), 0.1)


def _conv_block(block: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """A :class:`ConvBlock` (conv -> instance norm -> LeakyReLU) with :func:`_instance_norm`."""
    return _block(block.conv(x))


def _inner_block(block: nn.Module, coarse: torch.Tensor, fine: torch.Tensor) -> torch.Tensor:
    """``ConvBlock(1x1)(cat(nearest_up2(coarse), fine))`` without the concatenation.

    A 1x1 convolution of a concatenation is the sum of the two parts' convolutions, and it
    commutes with nearest upsampling, so the coarse part is convolved at its own resolution.
    """
    wgt = block.conv.weight
    cc = coarse.shape[1]
    up = F.interpolate(F.conv2d(coarse, wgt[:, :cc]), scale_factor=2.0, mode="nearest")
    return _block(up + F.conv2d(fine, wgt[:, cc:]))


class FeatureStemGraph(nn.Module):
    """The first layer's convolutions on half-resolution images (``image [N,3,h,w]``).

    Returns per kernel size of ``conv00`` its merged attention and feature branches
    ``[N, 3 + 8, h, w]`` (``branch0``, ``branch1``, ``branch2``). They depend on the image alone, so
    the engine computes the reference's once and shares it between all pairs of the view: only
    the epipole-dependent weighting, in :class:`FeatureTailGraph`, differs per pair.
    """

    def __init__(self, model: CDSMVSNet, temperature: float) -> None:
        super().__init__()
        self.conv00 = FastDynamicConv(model.feature.conv00.conv, temperature)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(m(image) for m in self.conv00.merged)


class FeatureTailGraph(nn.Module):
    """The rest of the feature network from :class:`FeatureStemGraph`'s branches.

    Inputs: ``branch0..2 [B,11,h,w]`` and ``epipole [N,3]`` (half-resolution homogeneous) with
    ``B = N`` (one image each) or ``B = 1`` (one image shared by N pairs: the reference). Outputs as
    :class:`FeatureGraph` for the N images. Instance normalisation is :func:`_instance_norm`, for
    torch's accuracy at large sizes.
    """

    def __init__(self, model: CDSMVSNet, temperature: float) -> None:
        super().__init__()
        f = model.feature
        t = temperature
        self.conv00 = FastDynamicConv(f.conv00.conv, t)
        self.conv01 = FastDynamicConv(f.conv01.conv, t)
        self.downsample1 = f.downsample1
        self.conv10 = FastDynamicConv(f.conv10.conv, t)
        self.conv11 = FastDynamicConv(f.conv11.conv, t)
        self.downsample2 = f.downsample2
        self.conv20 = FastDynamicConv(f.conv20.conv, t)
        self.conv21 = FastDynamicConv(f.conv21.conv, t)
        self.out1 = FastDynamicConv(f.out1, t)
        self.inner1 = f.inner1
        self.out2 = FastDynamicConv(f.out2, t)
        self.inner2 = f.inner2
        self.out3 = FastDynamicConv(f.out3, t)

    def forward(
        self, branch0: torch.Tensor, branch1: torch.Tensor, branch2: torch.Tensor, epipole: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        h, w = branch0.shape[-2:]
        d0 = _direction_products(epipole, h, w, 0)
        d1 = _direction_products(epipole, (h + 1) // 2, (w + 1) // 2, 1)
        d2 = _direction_products(epipole, (h + 3) // 4, (w + 3) // 4, 2)

        c = self.conv00
        curvs, outs = [], []
        for y in (branch0, branch1, branch2):
            a, o = torch.split(y, [3, c.cout], dim=1)
            curvs.append((a * d0).sum(dim=1, keepdim=True))
            outs.append(o)
        ws = c.weights(torch.cat(curvs, dim=1))
        y = ws[0] * outs[0]
        for k in range(1, c.k):
            y = y + ws[k] * outs[k]
        x = _block(y)

        (y,) = self.conv01(x, d0)
        c01 = _block(y)
        x = _conv_block(self.downsample1, c01)
        (y,) = self.conv10(x, d1)
        x = _block(y)
        (y,) = self.conv11(x, d1)
        c11 = _block(y)
        x = _conv_block(self.downsample2, c11)
        (y,) = self.conv20(x, d2)
        x = _block(y)
        (y,) = self.conv21(x, d2)
        c21 = _block(y)

        f1, nc1 = self.out1(c21, d2, True)
        f1 = torch.tanh(_instance_norm(f1))
        x = _inner_block(self.inner1, c21, c11)
        f2, nc2 = self.out2(x, d1, True)
        f2 = torch.tanh(_instance_norm(f2))
        x = _inner_block(self.inner2, f2, c01)
        f3, nc3 = self.out3(x, d0, True)
        f3 = torch.tanh(_instance_norm(f3))
        return f1, nc1.abs(), f2, nc2.abs(), f3, nc3.abs()


class VisGraph(nn.Module):
    """``Vis_s``: the visibility of each pair from its entropy and the reference's ``|NC|``."""

    def __init__(self, model: CDSMVSNet, stage: int) -> None:
        super().__init__()
        self.vis = model.stage_net.vis[stage]

    def forward(self, entropy: torch.Tensor, ref_curvature: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.vis(torch.cat([entropy, ref_curvature], dim=1)))


HEAD_LEN = 16 * 8 * 27 + 8 + 8 + 8 * 27


class Conv0Graph(nn.Module):
    """The first layer of the stage's 3D U-Net on a slab of hypotheses of the cost volume.

    ``cost [N, C, S + 2, H, W]`` holds S hypotheses and one more on each side (zeros past the
    volume's ends): the convolution pads only height and width, so slabs compute the volume's
    ``conv0`` exactly while the engine never holds the whole cost volume.
    """

    def __init__(self, model: CDSMVSNet, stage: int) -> None:
        super().__init__()
        self.block = model.cost_regularization[stage].conv0

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        b = self.block
        return F.relu(b.bn(F.conv3d(cost, b.conv.weight, padding=(0, 1, 1))))


class CostRestGraph(nn.Module):
    """The stage's 3D U-Net after ``conv0`` and up to its last transposed convolution.

    Input ``skip``, ``conv0``'s output ``[N,8,D,H,W]``. Outputs ``coarse`` (the input of
    ``conv11``, ``[N,16,D/2,H/2,W/2]``) and ``head``, the weights of the rest as one vector:
    ``conv11``'s ``[16, 8, 3, 3, 3]`` (in, out, kd, kh, kw), its batch norm folded to a scale and
    a shift ``[8]`` each, and ``prob``'s ``[8, 3, 3, 3]``. The engine computes
    ``prob(skip + ReLU(BN(conv11(coarse))))`` and the softmax itself (:func:`cost_head`): ONNX
    Runtime's transposed convolution and single-output convolution are its slowest operators
    on these volumes.
    """

    def __init__(self, model: CDSMVSNet, stage: int) -> None:
        super().__init__()
        self.reg: CostRegNet = model.cost_regularization[stage]
        scale, shift = bn_fold(self.reg.conv11.bn)
        head = torch.cat(
            [self.reg.conv11.conv.weight.flatten(), scale, shift, self.reg.prob.weight.flatten()]
        ).detach()
        assert head.numel() == HEAD_LEN
        self.register_buffer("head", head)

    def forward(self, skip: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r = self.reg
        c2 = r.conv2(r.conv1(skip))
        c4 = r.conv4(r.conv3(c2))
        x = r.conv6(r.conv5(c4))
        x = c4 + r.conv7(x)
        x = c2 + r.conv9(x)
        return x, self.head + 0.0


def cost_head(skip: torch.Tensor, coarse: torch.Tensor, head: torch.Tensor) -> torch.Tensor:
    """What the engine computes from :class:`CostRestGraph`'s outputs: the logits ``[N,D,H,W]``."""
    n1 = 16 * 8 * 27
    w = head[:n1].view(16, 8, 3, 3, 3)
    scale, shift = head[n1 : n1 + 8], head[n1 + 8 : n1 + 16]
    p = head[n1 + 16 :].view(1, 8, 3, 3, 3)
    t = F.conv_transpose3d(coarse, w, stride=2, padding=1, output_padding=1)
    y = skip + F.relu(t * scale.view(1, 8, 1, 1, 1) + shift.view(1, 8, 1, 1, 1))
    return F.conv3d(y, p, padding=1).squeeze(1)


class RefineGraph(nn.Module):
    def __init__(self, model: CDSMVSNet) -> None:
        super().__init__()
        self.refine = model.refine_network

    def forward(self, image: torch.Tensor, depth: torch.Tensor, depth_range: torch.Tensor) -> torch.Tensor:
        return self.refine(image, depth, depth_range[:, 0], depth_range[:, 1], depth_range[:, 2])


class RefineResGraph(nn.Module):
    """The refinement network's residual alone (``res`` of spec section 5, ``[N, H, W]``).

    Everything in it is a local convolution, so the engine runs it on bands of rows (with a
    margin wider than its receptive field) to bound memory at large sizes, and adds the globally
    upsampled depth itself: the ``align_corners=True`` upsampling depends on the whole image.
    """

    def __init__(self, model: CDSMVSNet) -> None:
        super().__init__()
        self.refine = model.refine_network

    def forward(self, image: torch.Tensor, depth: torch.Tensor, depth_range: torch.Tensor) -> torch.Tensor:
        r = self.refine
        iv = depth_range[:, 2].view(-1, 1, 1, 1)
        dmin = depth_range[:, 0].view(-1, 1, 1, 1) / iv
        dmax = depth_range[:, 1].view(-1, 1, 1, 1) / iv
        n = (depth.unsqueeze(1) / iv - dmin) / (dmax - dmin) * 10.0
        a = r.conv0(image)
        b = F.relu(r.bn(r.deconv(r.conv2(r.conv1(n)))))
        return r.res(r.conv3(torch.cat([b, a], dim=1))).squeeze(1)


def refine_from_res(depth: torch.Tensor, res: torch.Tensor, depth_range: torch.Tensor) -> torch.Tensor:
    """The refined depth from :class:`RefineResGraph`'s residual, as the engine forms it."""
    iv = depth_range[:, 2].view(-1, 1, 1, 1)
    dmin = depth_range[:, 0].view(-1, 1, 1, 1) / iv
    dmax = depth_range[:, 1].view(-1, 1, 1, 1) / iv
    n = (depth.unsqueeze(1) / iv - dmin) / (dmax - dmin) * 10.0
    up = F.interpolate(n, scale_factor=2.0, mode="bilinear", align_corners=True)
    return (((up + res.unsqueeze(1)) / 10.0 * (dmax - dmin) + dmin) * iv).squeeze(1)
