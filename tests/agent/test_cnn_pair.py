"""The learner's fused pass (common/agent/cnn_pair.py, FastLTC.forward_pair,
RecurrentQNet.forward_with_target) gives the values and gradients of the plain layers, ties in the pools
and real ViZDoom frames included."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from common.agent.cnn_pair import fusable, geometry, paired_features
from common.agent.ltc import FastLTC
from common.agent.models import PaperCNN, RecurrentQNet, build_model
from common.config import EnvConfig, LearnConfig, ModelConfig
from common.env.doom import DoomEnv
from common.learning.drqn import drqn_loss
from common.learning.replay import Batch

# float64: the fused and the plain computation agree to rounding; float32: the fused one is as close
# to float64 as the plain one (sums of many terms with cancellation, e.g. a bias gradient, lose ~3e-5
# of their scale in float32 either way)
REL64 = 1e-10
REL = 1e-5


def rel_diff(actual: torch.Tensor, expected: torch.Tensor) -> float:
    """max |actual - expected|, in units of ``expected``'s largest magnitude."""
    scale = float(expected.detach().abs().max()) or 1.0
    return float((actual.detach().double() - expected.detach().double()).abs().max()) / scale


def assert_close(actual: torch.Tensor, expected: torch.Tensor, rel: float) -> None:
    diff = rel_diff(actual, expected)
    assert diff <= rel, f"max |diff| {diff:.3g} of the scale, above {rel:g}"


def assert_as_exact(fused: torch.Tensor, plain: torch.Tensor, exact: torch.Tensor) -> None:
    """``fused`` (float32) is within 1e-5 of ``exact`` (float64), or no further from it than four times
    the plain float32 computation is (rounding errors are noise: one or the other comes out closer; a
    loss of precision, such as a BatchNorm run in a layout its kernel sums less exactly, is 10x)."""
    plain_err = rel_diff(plain, exact)
    assert_close(fused, exact, max(REL, 4 * plain_err))


@pytest.fixture(scope="module")
def doom_frames() -> torch.Tensor:
    """176 real 85x85 frames of basic (random play, seeded): flat walls and floor make pool ties."""
    env = DoomEnv(EnvConfig(), seed=3)
    rng = np.random.default_rng(0)
    frames: list[np.ndarray] = []
    try:
        obs, _ = env.reset(seed=3)
        while len(frames) < 176:
            frames.append(obs)
            obs, _, term, trunc, _ = env.step(int(rng.integers(3)))
            if term or trunc:
                obs, _ = env.reset()
    finally:
        env.close()
    return torch.from_numpy(np.stack(frames))


def perturbed(seed: int) -> PaperCNN:
    """A PaperCNN off its initialisation, with running statistics that are not the identity."""
    g = torch.Generator().manual_seed(seed)
    cnn = PaperCNN()
    with torch.no_grad():
        for p in cnn.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
        for i in (3, 7):
            bn = cnn.layers[i]
            assert (
                isinstance(bn, nn.BatchNorm2d) and bn.running_mean is not None and bn.running_var is not None
            )
            bn.running_mean.normal_(0.0, 0.2, generator=g)
            bn.running_var.uniform_(0.5, 2.0, generator=g)
    return cnn


def synthetic_frames(n: int, size: int = 85, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (n, size, size), dtype=torch.uint8, generator=g)
    frames[:, size // 3 : size // 2, :] = 7  # a flat band: equal patches tie in every pool
    frames[:, :, -10:] = 0
    return frames


def plain_features(cnn: PaperCNN, frames: torch.Tensor) -> torch.Tensor:
    dtype = next(cnn.parameters()).dtype
    return cnn.layers(frames.unsqueeze(1).to(dtype) / 255).flatten(1)


@pytest.mark.parametrize("source", ["doom", "synthetic"])
def test_paired_features_are_the_plain_layers_in_float64(source: str, doom_frames: torch.Tensor) -> None:
    frames = doom_frames if source == "doom" else synthetic_frames(176)
    online, target = perturbed(0).double().train(), perturbed(1).double().eval()
    plain_online, plain_target = copy.deepcopy(online), copy.deepcopy(target)
    features, target_features = paired_features(online, target, frames)
    expected = plain_features(plain_online, frames)
    with torch.no_grad():
        expected_target = plain_features(plain_target, frames)
    assert features.shape == expected.shape == (176, 80)
    assert features.dtype == torch.float64
    assert_close(features, expected, REL64)
    assert_close(target_features, expected_target, REL64)
    assert not target_features.requires_grad
    g = torch.randn(expected.shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    (features * g).sum().backward()
    (expected * g).sum().backward()
    for (name, p), q in zip(online.named_parameters(), plain_online.parameters(), strict=True):
        assert p.grad is not None and q.grad is not None, name
        assert_close(p.grad, q.grad, REL64)
    for (name, a), b in zip(online.state_dict().items(), plain_online.state_dict().values(), strict=True):
        assert torch.allclose(a.double(), b.double(), rtol=1e-12, atol=1e-12), name  # running statistics
    assert all(p.grad is None for p in target.parameters())


@pytest.mark.parametrize("source", ["doom", "synthetic"])
def test_paired_features_in_float32_are_as_exact_as_the_plain_layers(
    source: str, doom_frames: torch.Tensor
) -> None:
    frames = doom_frames if source == "doom" else synthetic_frames(176)
    online, target = perturbed(2).train(), perturbed(3).eval()
    plain, exact = copy.deepcopy(online), copy.deepcopy(online).double()
    features, _ = paired_features(online, target, frames)
    expected, reference = plain_features(plain, frames), plain_features(exact, frames)
    assert_as_exact(features, expected, reference)
    g = torch.randn(expected.shape, generator=torch.Generator().manual_seed(6))
    (features * g).sum().backward()
    (expected * g).sum().backward()
    (reference * g.double()).sum().backward()
    for (name, p), q, r in zip(
        online.named_parameters(), plain.parameters(), exact.parameters(), strict=True
    ):
        assert p.grad is not None and q.grad is not None and r.grad is not None, name
        assert_as_exact(p.grad, q.grad, r.grad)


@pytest.mark.parametrize("size", [100, 120])
def test_other_frame_sizes(size: int) -> None:
    online, target = PaperCNN(size).train(), PaperCNN(size).eval()
    assert fusable(online, size) and geometry(size) is not None
    frames = synthetic_frames(8, size, seed=size)
    plain = copy.deepcopy(online)
    features, _ = paired_features(online, target, frames)
    assert_close(features, plain(frames).flatten(1), 1e-5)


def test_only_the_papers_layer_stack_is_fused() -> None:
    assert fusable(PaperCNN(), 85)
    other = PaperCNN()
    other.layers[4] = nn.Conv2d(10, 20, 3, padding=1)
    assert not fusable(other, 85)
    assert not fusable(PaperCNN(), 16) and geometry(16) is None  # frames too small: the maps vanish


def real_batch(frames: torch.Tensor, state_size: int, seed: int = 0) -> Batch:
    """16 sequences of 10 steps over the given 176 frames, mid-episode and first, some ended early."""
    g = torch.Generator().manual_seed(seed)
    b, t = 16, 10
    mask = torch.ones(b, t, dtype=torch.bool)
    mask[3, 6:] = False
    terminated = torch.zeros(b, t, dtype=torch.bool)
    terminated[3, 5] = True
    truncated = torch.zeros(b, t, dtype=torch.bool)
    truncated[7, 9] = True
    return Batch(
        obs=frames.reshape(b, t + 1, *frames.shape[1:]),
        actions=torch.randint(0, 3, (b, t), generator=g),
        rewards=torch.randn(b, t, generator=g) * 0.1,
        terminated=terminated,
        truncated=truncated,
        mask=mask,
        state=(torch.rand(b, state_size, generator=g) - 0.5),
        first=torch.arange(b) % 4 == 0,
        weights=torch.rand(b, generator=g) * 0.5 + 0.5,
        indices=torch.arange(b),
    )


class Plain(nn.Module):
    """A network seen only through ``forward``: the learner's loss then runs each one on its own."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.net(obs, state)


def update_pair(name: str, dtype: torch.dtype) -> tuple[RecurrentQNet, RecurrentQNet]:
    """A fresh online network of ``name`` and a target some updates behind (other weights)."""
    torch.manual_seed(0)
    online = build_model(ModelConfig(name=name)).to(dtype)
    target = copy.deepcopy(online)
    with torch.no_grad():
        for p in target.parameters():
            if p.requires_grad:
                p.add_(0.02 * torch.randn_like(p))
    return online, target


def loss_and_grads(
    online: nn.Module, target: nn.Module, batch: Batch, plain: bool
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """drqn_loss fused (both networks in one pass) or plain (each network's own forward): the loss,
    the TD errors and every trainable parameter's gradient."""
    args = (Plain(online), Plain(target)) if plain else (online, target)
    loss, metrics = drqn_loss(*args, batch, LearnConfig(), burn_in=2)
    loss.backward()
    grads = [p.grad for p in online.parameters() if p.requires_grad]
    assert all(g is not None for g in grads)
    return loss.detach(), metrics["td"], grads  # type: ignore[return-value]


MODELS = ["ncp", "gru", "lstm", "cfc", "rowwise"]


@pytest.mark.parametrize("name", MODELS)
def test_the_update_is_the_plain_forwards_in_float64(name: str, doom_frames: torch.Tensor) -> None:
    """The same batch of real frames and the same weights through the learner's loss, fused and plain:
    the loss, the TD errors and every gradient agree to rounding."""
    online, target = update_pair(name, torch.float64)
    plain_online, plain_target = copy.deepcopy(online), copy.deepcopy(target)
    batch = real_batch(doom_frames, online.state_size)
    batch = batch._replace(
        state=batch.state.double(), weights=batch.weights.double(), rewards=batch.rewards.double()
    )
    loss, td, grads = loss_and_grads(online, target, batch, plain=False)
    plain_loss, plain_td, plain_grads = loss_and_grads(plain_online, plain_target, batch, plain=True)
    assert_close(loss, plain_loss, REL64)
    assert_close(td, plain_td, REL64)
    for g, h in zip(grads, plain_grads, strict=True):
        assert_close(g, h, REL64)


@pytest.mark.parametrize("name", MODELS)
def test_the_update_in_float32_is_as_exact_as_the_plain_forwards(
    name: str, doom_frames: torch.Tensor
) -> None:
    """In float32 (what the learner runs) the loss and the gradients are within 1e-5 of float64, or as
    close as the plain float32 computation."""
    online, target = update_pair(name, torch.float32)
    plain_online, plain_target = copy.deepcopy(online), copy.deepcopy(target)
    exact_online, exact_target = copy.deepcopy(online).double(), copy.deepcopy(target).double()
    batch = real_batch(doom_frames, online.state_size)
    batch64 = batch._replace(
        state=batch.state.double(), weights=batch.weights.double(), rewards=batch.rewards.double()
    )
    loss, _, grads = loss_and_grads(online, target, batch, plain=False)
    plain_loss, _, plain_grads = loss_and_grads(plain_online, plain_target, batch, plain=True)
    exact_loss, _, exact_grads = loss_and_grads(exact_online, exact_target, batch64, plain=True)
    assert_as_exact(loss, plain_loss, exact_loss)
    assert_close(loss, plain_loss, REL)
    for g, h, e in zip(grads, plain_grads, exact_grads, strict=True):
        assert_as_exact(g, h, e)


@pytest.mark.parametrize("source", ["doom", "synthetic"])
def test_a_single_network_in_eval_mode_takes_the_fused_path(source: str, doom_frames: torch.Tensor) -> None:
    """PaperCNN's forward without a gradient in eval mode (actors, infer): the fused path, the plain
    layers' values (float64: 1e-10; float32: 1e-5)."""
    frames = doom_frames[:8] if source == "doom" else synthetic_frames(8)
    for dtype, rel in ((torch.float64, REL64), (torch.float32, REL)):
        cnn = perturbed(4).to(dtype).eval()
        with torch.no_grad():
            fused = cnn(frames)
            plain = plain_features(cnn, frames).view_as(fused)
        assert fused.shape == (8, 20, 2, 2) and fused.dtype == dtype
        assert_close(fused, plain, rel)


@pytest.mark.parametrize("name", ["ncp", "gru"])
def test_an_update_after_inference_mode_forwards(name: str, doom_frames: torch.Tensor) -> None:
    """Constants cached while an actor or an evaluation runs under ``torch.inference_mode`` (the frame
    geometry, the LTC's structure and solver constants) serve a later training update: the update
    runs, and equals one with nothing cached before."""
    from common.agent import cnn_pair

    batch = real_batch(doom_frames, build_model(ModelConfig(name=name)).state_size)
    expected = loss_and_grads(*update_pair(name, torch.float32), batch, plain=False)
    for cache in (cnn_pair.geometry, cnn_pair._offsets_cpu):
        cache.cache_clear()
    online, target = update_pair(name, torch.float32)
    with torch.inference_mode():
        for net in (online, target):
            net.eval()
            net(batch.obs[:2], batch.state[:2])
            net.train()
    loss, td, grads = loss_and_grads(online, target, batch, plain=False)
    assert torch.equal(loss, expected[0]) and torch.equal(td, expected[1])
    for g, e in zip(grads, expected[2], strict=True):
        assert torch.equal(g, e)
    cached = [t for m in target.modules() if isinstance(m, FastLTC) for t in m._prepared or ()]
    assert (name == "ncp") == bool(cached)
    assert not any(t.grad_fn is not None or t.is_inference() for t in cached)  # no graph kept
