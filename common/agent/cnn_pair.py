"""The paper's CNN for the learner: the online and the target network over the same frames in one pass.

The learner's update runs :class:`~common.agent.models.PaperCNN` three times over its 176 frames (online
forward, target forward, online backward). Its two convolutions are the worst case for the library
kernels (1 and 10 input channels, a 3x3 kernel), and each max pool keeps one of 9 or 25 values, so the
plain layers spend most of their time moving data. :func:`paired_features` computes the same values
and gradients with a few large operations:

* **Pool windows as blocks.** For conv 1 each frame's patches are gathered once, in the order
  (window position ``b`` of 9, pooled position ``p``, 3x3 tap); the conv is one batched matmul over
  them, for both networks' filters at once (the target's 10 filters ride along with the online
  one's), and the pool is a max over ``b``. Conv 2 likewise, over only the 10x10 outputs its 5x5 pool
  reads (the last two rows and columns of the 12x12 map never reach the output).
* **The max with its argmax** is ``max_pool2d`` of a channels-last view whose window is ``b`` and whose
  channels are the contiguous positions: one vectorised pass, first maximum on ties (as
  ``nn.MaxPool2d``).
* **Sparse backward.** A pool passes each window's gradient to one conv output, so the filter gradient
  is an ``embedding_bag`` over the patches at the argmaxes (one bag per frame and filter) instead of a
  dense correlation, and conv 2's input gradient adds each filter, scaled, at its argmax patch.
* BatchNorm and ReLU are the modules' own (the online network's batch statistics and running
  averages, the target's running statistics), so the state_dict and every buffer stay as they are.
  BatchNorm runs on the frame-major layout [N, C, H, W], whose CPU kernel sums as exactly as the plain
  layers' (with the channel outermost it loses precision in float32).

:func:`eval_features` is the same forward for one network without a gradient (actors, ``infer``).
tests/agent/test_cnn_pair.py checks values and gradients against the plain layers (float64: 1e-10), ties
included; ``ncpdoom bench learner`` and ``docs/perf/options.py`` measure it.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, cast

import torch
import torch.nn.functional as F
from torch import nn


class Geometry(NamedTuple):
    """Index tables of the two conv + pool stages for one frame size (constants, built once)."""

    frame: int
    pooled1: int  # side of conv 1's pooled map (85: 14)
    pooled2: int  # side of conv 2's pooled map (85: 2)
    patches1: torch.Tensor  # [9 * P1 * 9] pixel of each (window position, pooled position, tap)
    patches2: torch.Tensor  # [25 * P2 * 90] map entry of each (window position, pooled position, tap)


@functools.cache
def geometry(frame: int) -> Geometry | None:
    """The index tables for ``frame`` x ``frame`` inputs, or None where the maps vanish.

    Built outside inference mode: the cache outlives the call, and an inference tensor saved for a
    later training backward is an error."""
    with torch.inference_mode(False), torch.no_grad():
        return _build_geometry(frame)


def _build_geometry(frame: int) -> Geometry | None:
    conv1 = (frame - 3) // 2 + 1
    pooled1 = conv1 // 3
    pooled2 = (pooled1 - 2) // 5
    if pooled2 < 1:
        return None
    a = torch.arange
    # conv 1 (3x3, stride 2) output (3 pi + wi, 3 pj + wj) reads pixel (6 pi + 2 wi + ki, 6 pj + 2 wj + kj)
    wi, wj = a(3).view(3, 1, 1, 1, 1, 1), a(3).view(1, 3, 1, 1, 1, 1)
    pi, pj = a(pooled1).view(1, 1, -1, 1, 1, 1), a(pooled1).view(1, 1, 1, -1, 1, 1)
    ki, kj = a(3).view(1, 1, 1, 1, 3, 1), a(3).view(1, 1, 1, 1, 1, 3)
    patches1 = ((6 * pi + 2 * wi + ki) * frame + 6 * pj + 2 * wj + kj).reshape(-1)
    # conv 2 (3x3 over 10 channels) output (5 qi + wi, 5 qj + wj) reads map entry (c, 5 qi + wi + ki, ...)
    wi, wj = a(5).view(5, 1, 1, 1, 1, 1, 1), a(5).view(1, 5, 1, 1, 1, 1, 1)
    qi, qj = a(pooled2).view(1, 1, -1, 1, 1, 1, 1), a(pooled2).view(1, 1, 1, -1, 1, 1, 1)
    c = a(10).view(1, 1, 1, 1, -1, 1, 1)
    ki, kj = a(3).view(1, 1, 1, 1, 1, 3, 1), a(3).view(1, 1, 1, 1, 1, 1, 3)
    side = pooled1
    patches2 = (c * side * side + (5 * qi + wi + ki) * side + 5 * qj + wj + kj).reshape(-1)
    return Geometry(frame, pooled1, pooled2, patches1, patches2)


def fusable(cnn: nn.Module, frame: int) -> bool:
    """Whether ``cnn`` is the paper's layer stack, which :func:`paired_features` computes."""
    layers = getattr(cnn, "layers", None)
    if not isinstance(layers, nn.Sequential) or len(layers) != 8 or geometry(frame) is None:
        return False
    conv1, pool1, relu1, bn1, conv2, pool2, relu2, bn2 = layers
    return (
        _plain_conv(conv1, 1, 10, 2)
        and _plain_conv(conv2, 10, 20, 1)
        and _plain_pool(pool1, 3)
        and _plain_pool(pool2, 5)
        and isinstance(relu1, nn.ReLU)
        and isinstance(relu2, nn.ReLU)
        and isinstance(bn1, nn.BatchNorm2d)
        and isinstance(bn2, nn.BatchNorm2d)
    )


def _plain_conv(layer: nn.Module, cin: int, cout: int, stride: int) -> bool:
    return (
        isinstance(layer, nn.Conv2d)
        and (layer.in_channels, layer.out_channels) == (cin, cout)
        and layer.kernel_size == (3, 3)
        and layer.stride == (stride, stride)
        and layer.padding == (0, 0)
        and layer.dilation == (1, 1)
        and layer.groups == 1
        and layer.bias is not None
    )


def _plain_pool(layer: nn.Module, k: int) -> bool:
    return (
        isinstance(layer, nn.MaxPool2d)
        and layer.kernel_size in (k, (k, k))
        and layer.stride in (k, (k, k))
        and layer.padding in (0, (0, 0))
        and layer.dilation in (1, (1, 1))
        and not layer.ceil_mode
    )


def _block_max(y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``y`` [M, B, P] -> its max over ``B`` [M, P] and the first argmax ``b`` [M, P] (int64).

    ``y``'s memory read as a channels-last image [M, P, 1, B] (channels P, one row, B columns) with a
    1 x B window is exactly this max; ``max_pool2d`` vectorises it over the contiguous P and keeps the
    first maximum on ties, as ``nn.MaxPool2d``."""
    m, b, p = y.shape
    image = y.view(m, 1, b, p).permute(0, 3, 1, 2)  # logical [M, P, 1, B], channels-last in memory
    values, where = F.max_pool2d(image, (1, b), (1, b), return_indices=True)
    return values.view(m, p), where.view(m, p)


def _filter_grad(grad: torch.Tensor, rows: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
    """The filters' gradient [C, K]: the pooled gradients ``grad`` [N, C, P] times the patches at their
    argmaxes (``rows``: rows of ``patches`` [R, K]), summed per filter: one bag per frame and filter,
    then a sum over the frames."""
    n, c, p = grad.shape
    per_frame = F.embedding_bag(
        rows.reshape(n * c, p), patches, mode="sum", per_sample_weights=grad.reshape(n * c, p)
    )
    return per_frame.view(n, c, -1).sum(0)


@functools.cache
def _offsets_cpu(frames: int, stride: int, p: int) -> torch.Tensor:
    with torch.inference_mode(False), torch.no_grad():  # cached: see geometry()
        return (torch.arange(frames).view(frames, 1, 1) * stride + torch.arange(p).view(1, 1, p)).contiguous()


def _frame_offsets(frames: int, stride: int, p: int, device: torch.device) -> torch.Tensor:
    """[frames, 1, p]: ``frame * stride + position``."""
    return _offsets_cpu(frames, stride, p).to(device)


def _conv_pool(w: torch.Tensor, patches: torch.Tensor, blocks: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Filters ``w`` [C, K] over ``patches`` [N, blocks * P, K] and the max over the blocks: the pooled
    maps [N, C, P] and the block of each maximum [N, C, P]."""
    n, rows, k = patches.shape
    c = w.shape[0]
    y = torch.bmm(w.unsqueeze(0).expand(n, c, k), patches.transpose(1, 2))  # [N, C, blocks * P]
    p = rows // blocks
    pooled, where = _block_max(y.view(n * c, blocks, p))
    return pooled.view(n, c, p), where.view(n, c, p)


def _argmax_rows(where: torch.Tensor, rows: int, p: int) -> torch.Tensor:
    """The row of ``patches.reshape(-1, K)`` of each maximum: ``frame * rows + block * P + position``."""
    n = where.shape[0]
    return torch.add(_frame_offsets(n, rows, p, where.device), where, alpha=p)


class _Conv1Pool(torch.autograd.Function):
    """Conv 1 and its max pool for the online filters (with a gradient) and the target filters (without)
    on the same patches [N, 9 * P1, 9] (rows: window position, pooled position); returns each network's
    pooled maps [N, 10, P1]."""

    @staticmethod
    def forward(
        ctx: Any, patches: torch.Tensor, w_online: torch.Tensor, w_target: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        c = w_online.shape[0]
        both, where = _conv_pool(torch.cat([w_online, w_target]), patches, 9)  # one product, one pool
        online, target = both[:, :c].contiguous(), both[:, c:].contiguous()
        ctx.save_for_backward(patches, _argmax_rows(where[:, :c], patches.shape[1], online.shape[2]))
        ctx.mark_non_differentiable(target)
        return online, target

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor, _target: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        patches, rows = ctx.saved_tensors
        k = patches.shape[-1]
        need = ctx.needs_input_grad[1]
        grad_w = _filter_grad(grad.contiguous(), rows, patches.view(-1, k)) if need else None
        return None, grad_w, None


class _Conv2Pool(torch.autograd.Function):
    """Conv 2 (no bias) and its max pool: maps [N, 10 * P1 * P1] and filters [20, 90] (taps ordered
    channel, row, column, as ``Conv2d.weight``) -> pooled [N, 20, P2 * P2]."""

    @staticmethod
    def forward(ctx: Any, maps: torch.Tensor, w: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        n = maps.shape[0]
        k = w.shape[1]
        patches = maps.index_select(1, index).view(n, -1, k)  # [N, 25 * P2, 90]
        pooled, where = _conv_pool(w, patches, 25)
        ctx.save_for_backward(patches, _argmax_rows(where, patches.shape[1], pooled.shape[2]), w, index)
        ctx.width = maps.shape[1]
        return pooled

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        patches, rows, w, index = ctx.saved_tensors
        grad = grad.contiguous()
        n, c, p = grad.shape
        k = w.shape[1]
        need_maps, need_w, _ = ctx.needs_input_grad
        grad_w = _filter_grad(grad, rows, patches.view(-1, k)) if need_w else None
        grad_maps = None
        if need_maps:
            # each pooled gradient puts its filter, scaled, on the patch at its argmax
            grad_patches = torch.zeros_like(patches).view(-1, k)
            grad_patches.index_add_(
                0, rows.view(-1), (grad.view(n, c, p, 1) * w.view(1, c, 1, k)).view(-1, k)
            )
            grad_maps = grad.new_zeros(n, ctx.width)
            grad_maps.index_add_(1, index, grad_patches.view(n, -1))
        return grad_maps, grad_w, None


def paired_features(
    online: nn.Module, target: nn.Module, frames: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 frames [N, H, W] -> (online features [N, 80] with a gradient, target features [N, 80]).

    Both are :class:`~common.agent.models.PaperCNN` layer stacks (:func:`fusable`); each keeps its mode (the
    learner's online network trains, updating its BatchNorm statistics; the target evaluates)."""
    n, h, _ = frames.shape
    geo = geometry(h)
    assert geo is not None
    on, tg = _Stack.of(online), _Stack.of(target)
    x = frames.reshape(n, h * h).to(on.conv1.weight.dtype).div_(255.0)
    patches = x.index_select(1, geo.patches1).view(n, -1, 9)  # [N, 9 * P1, 9]
    w_target = tg.conv1.weight.detach().reshape(10, 9)
    # torch's autograd.Function.apply is untyped
    p_on, p_tg = _Conv1Pool.apply(  # type: ignore[no-untyped-call]
        patches, on.conv1.weight.reshape(10, 9), w_target
    )
    with torch.no_grad():
        target_maps = tg.stage2(tg.stage1(p_tg, geo.pooled1), geo)
    online_maps = on.stage2(on.stage1(p_on, geo.pooled1), geo)
    return online_maps, target_maps


def eval_features(cnn: nn.Module, frames: torch.Tensor) -> torch.Tensor:
    """One network's features [N, 80] without a gradient, in eval mode (actors, ``infer``): the fused
    path of :func:`paired_features` for a single network, faster than the plain layers at an actor's
    batch (docs/performance.md)."""
    n, h, _ = frames.shape
    geo = geometry(h)
    assert geo is not None
    stack = _Stack.of(cnn)
    x = frames.reshape(n, h * h).to(stack.conv1.weight.dtype).div_(255.0)
    patches = x.index_select(1, geo.patches1).view(n, -1, 9)
    pooled, _ = _conv_pool(stack.conv1.weight.reshape(10, 9), patches, 9)
    return stack.stage2(stack.stage1(pooled, geo.pooled1), geo)


class _Stack(NamedTuple):
    """The layers of a :class:`~common.agent.models.PaperCNN` that carry parameters or a mode."""

    conv1: nn.Conv2d
    relu1: nn.Module
    bn1: nn.BatchNorm2d
    conv2: nn.Conv2d
    relu2: nn.Module
    bn2: nn.BatchNorm2d

    @classmethod
    def of(cls, cnn: nn.Module) -> _Stack:
        conv1, _, relu1, bn1, conv2, _, relu2, bn2 = cast(nn.Sequential, cnn.layers)
        return cls(
            cast(nn.Conv2d, conv1),
            relu1,
            cast(nn.BatchNorm2d, bn1),
            cast(nn.Conv2d, conv2),
            relu2,
            cast(nn.BatchNorm2d, bn2),
        )

    def stage1(self, pooled: torch.Tensor, side: int) -> torch.Tensor:
        """Bias, ReLU and BatchNorm of conv 1's pooled maps [N, 10, side * side] -> [N, 10 * side^2]."""
        n, c, _ = pooled.shape
        assert self.conv1.bias is not None
        h = self.relu1(pooled + self.conv1.bias.view(1, c, 1))
        normed: torch.Tensor = self.bn1(h.view(n, c, side, side))
        return normed.view(n, -1)

    def stage2(self, maps: torch.Tensor, geo: Geometry) -> torch.Tensor:
        """Conv 2, its pool, bias, ReLU and BatchNorm: maps [N, 10 * P1 * P1] -> features
        [N, 20 * P2 * P2] (ordered channel, row, column, as the plain layers' flattened output)."""
        n = maps.shape[0]
        assert self.conv2.bias is not None
        # [N, 20, P2^2]; torch's autograd.Function.apply is untyped
        pooled = _Conv2Pool.apply(  # type: ignore[no-untyped-call]
            maps, self.conv2.weight.reshape(20, 90), geo.patches2
        )
        h = self.relu2(pooled + self.conv2.bias.view(1, -1, 1))
        normed: torch.Tensor = self.bn2(h.view(n, 20, geo.pooled2, geo.pooled2))
        return normed.view(n, -1)
