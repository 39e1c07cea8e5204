"""The CPU fast paths outside the LTC give the very same numbers as the code they replace."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from common.agent.models import FrameConv2d, MaxPool2d, PaperCNN, build_model
from common.config import ModelConfig


@pytest.mark.parametrize(("shape", "k"), [((3, 10, 42, 42), 3), ((2, 20, 12, 12), 5), ((1, 4, 7, 8), 2)])
def test_maxpool_values_are_max_pool2d_exactly(shape: tuple[int, ...], k: int) -> None:
    x = torch.randint(0, 4, shape).float()  # many ties inside windows
    x[0, 0, 0, 0] = float("nan")
    pool = MaxPool2d(k)
    with torch.no_grad():
        torch.testing.assert_close(pool(x), F.max_pool2d(x, k), equal_nan=True, rtol=0, atol=0)


def test_maxpool_with_gradients_is_nn_maxpool2d() -> None:
    x = torch.randint(0, 3, (2, 10, 42, 42)).float()
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    ya, yb = MaxPool2d(3)(a), nn.MaxPool2d(3)(b)
    g = torch.randn_like(ya)
    ya.backward(g)
    yb.backward(g)
    assert a.grad is not None and b.grad is not None
    assert torch.equal(ya, yb) and torch.equal(a.grad, b.grad)  # ties: the first maximum gets it


def test_cnn_outputs_are_unchanged_by_the_fast_pool() -> None:
    cnn = PaperCNN().eval()
    plain = PaperCNN().eval()
    plain.load_state_dict(cnn.state_dict())
    plain.layers[1] = nn.MaxPool2d(3)
    frames = torch.randint(0, 256, (6, 85, 85), dtype=torch.uint8)
    frames[:, 30:60, 30:60] = 128  # flat regions: ties
    with torch.no_grad():
        assert torch.equal(cnn(frames), plain(frames))


@pytest.mark.parametrize("name", ["ncp", "gru", "rowwise"])
def test_state_dict_keys_are_unchanged(name: str) -> None:
    keys = list(build_model(ModelConfig(name=name)).state_dict())
    assert "cnn.layers.0.weight" in keys and "cnn.layers.3.running_mean" in keys
    assert "cnn.layers.4.weight" in keys and "cnn.layers.7.running_var" in keys


def test_frame_conv_forward_is_conv2d_and_its_weight_gradient_is_exact() -> None:
    conv = FrameConv2d(1, 10, kernel_size=3, stride=2)
    plain = nn.Conv2d(1, 10, kernel_size=3, stride=2)
    plain.load_state_dict(conv.state_dict())
    x = torch.rand(12, 1, 85, 85)
    y, y_plain = conv(x), plain(x)
    assert torch.equal(y, y_plain)
    g = torch.randn_like(y)
    y.backward(g)
    y_plain.backward(g)
    ref = nn.Conv2d(1, 10, kernel_size=3, stride=2).double()
    ref.load_state_dict(plain.state_dict())
    ref(x.double()).backward(g.double())
    assert conv.bias is not None and plain.bias is not None and ref.bias is not None
    for fast, std, exact in ((conv.weight, plain.weight, ref.weight), (conv.bias, plain.bias, ref.bias)):
        assert fast.grad is not None and std.grad is not None and exact.grad is not None
        scale = exact.grad.abs().max()
        assert (fast.grad.double() - exact.grad).abs().max() / scale <= 1e-6  # at least as exact as
        assert (fast.grad - std.grad).abs().max() / scale <= 1e-4  # the convolution backward


def test_frame_conv_falls_back_when_its_input_needs_a_gradient() -> None:
    conv = FrameConv2d(1, 4, kernel_size=3, stride=2)
    x = torch.rand(2, 1, 9, 9, requires_grad=True)
    conv(x).sum().backward()
    assert x.grad is not None and conv.weight.grad is not None


def test_models_train_the_same_with_the_fast_paths() -> None:
    """One gradient step of the whole CNN: the fast weight-gradient path moves the weights as the
    convolution backward does (to float rounding)."""
    fast = PaperCNN().train()
    plain = PaperCNN().train()
    plain.load_state_dict(fast.state_dict())
    plain.layers[0] = nn.Conv2d(1, 10, kernel_size=3, stride=2)
    plain.layers[0].load_state_dict(fast.layers[0].state_dict())
    frames = torch.randint(0, 256, (16, 85, 85), dtype=torch.uint8)
    for model in (fast, plain):
        model.zero_grad()
        model(frames).square().mean().backward()
    for (name, a), b in zip(fast.named_parameters(), plain.parameters(), strict=True):
        assert a.grad is not None and b.grad is not None, name
        assert (a.grad - b.grad).abs().max() <= 1e-4 * max(float(b.grad.abs().max()), 1e-3), name
