"""The fast LTC (common/agent/ltc.py) against ncps's reference on identical weights and inputs.

Outputs, final states and every gradient (parameters, inputs, initial state) must agree to 1e-5 in
float32 (and to float64 rounding in float64); the state_dict, parameter order and initialisation are
ncps's own, so checkpoints, the optimiser state and the wire format carry over unchanged.
"""

from __future__ import annotations

import copy

import pytest
import torch
from ncps.torch import LTC
from ncps.wirings import FullyConnected

from common.agent.ltc import FastLTC, _LTCUnfold
from common.agent.models import NCPQNet, RowwiseQNet, build_model, make_wiring
from common.config import LearnConfig, ModelConfig
from common.learning.checkpoint import load_checkpoint, save_checkpoint
from common.learning.drqn import DRQNLearner
from common.learning.replay import Batch
from services.bench.ltc import ltc_pair

TOL = 1e-5


def pair(
    in_features: int = 80, dtype: torch.dtype = torch.float32, perturb: bool = True, **kwargs
) -> tuple[LTC, FastLTC]:
    """An ncps LTC and a FastLTC with the same weights (perturbed off the initial values), the pair
    ``ncpdoom bench ltc`` times."""
    ref, fast = ltc_pair(ModelConfig(), in_features, seed=1, scale=0.2 if perturb else 0.0, **kwargs)
    return ref.to(dtype), fast.to(dtype)


def run_both(
    ref: LTC, fast: FastLTC, x: torch.Tensor, h0: torch.Tensor | None, grad: bool
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Outputs and (if ``grad``) gradients of both modules under one random linear loss."""
    results = []
    g = torch.Generator().manual_seed(2)
    weights: list[torch.Tensor] = []
    for module in (ref, fast):
        module.zero_grad()
        xi = x.clone().requires_grad_(grad)
        hi = h0.clone().requires_grad_(grad) if h0 is not None else None
        with torch.set_grad_enabled(grad):
            y, h = module(xi, hi)
        out = [y.detach(), h.detach()]
        if grad:
            if not weights:  # drawn in float32 whatever the dtype, so float64 runs see the same loss
                weights = [torch.randn(t.shape, generator=g).to(t.dtype) for t in (y, h)]
            ((y * weights[0]).sum() + (h * weights[1]).sum()).backward()
            out += [p.grad for p in module.parameters() if p.requires_grad]
            out.append(xi.grad)
            if hi is not None:
                out.append(hi.grad)
        results.append(out)
    return results[0], results[1]


def max_diff(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    """The largest difference, each tensor's relative to its own scale where that is above 1: a
    gradient summed over a batch of 32 sequences of 16 steps reaches tens, and float32 rounding differs
    by CPU (its vector width changes the order of the sums)."""
    assert len(a) == len(b)

    def diff(x: torch.Tensor, y: torch.Tensor) -> float:
        return float((x - y).abs().max() / max(1.0, float(x.abs().max()))) if x.numel() else 0.0

    return max(diff(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("batch", [1, 2, 5, 16])
@pytest.mark.parametrize("with_state", [False, True])
def test_inference_matches_ncps(batch: int, with_state: bool) -> None:
    ref, fast = pair()
    x = torch.rand(batch, 1, 80)
    h0 = torch.rand(batch, 23) * 2 - 1 if with_state else None
    a, b = run_both(ref, fast, x, h0, grad=False)
    assert max_diff(a, b) <= TOL


@pytest.mark.parametrize(("batch", "seq_len"), [(1, 1), (3, 4), (16, 11), (32, 11), (32, 16)])
@pytest.mark.parametrize("with_state", [False, True])
def test_training_outputs_and_gradients_match_ncps(batch: int, seq_len: int, with_state: bool) -> None:
    ref, fast = pair()
    x = torch.rand(batch, seq_len, 80)
    h0 = torch.rand(batch, 23) * 2 - 1 if with_state else None
    a, b = run_both(ref, fast, x, h0, grad=True)
    assert max_diff(a, b) <= TOL


def test_float64_agrees_to_rounding() -> None:
    """In float64 the two differ only by summation order: the maths is the same."""
    ref, fast = pair(dtype=torch.float64)
    x = torch.rand(8, 7, 80, dtype=torch.float64)
    h0 = torch.rand(8, 23, dtype=torch.float64) - 0.5
    a, b = run_both(ref, fast, x, h0, grad=True)
    assert max_diff(a, b) <= 1e-11
    a, b = run_both(ref, fast, x, h0, grad=False)
    assert max_diff(a, b) <= 1e-12


def test_hand_written_backward_passes_gradcheck() -> None:
    _, fast = pair(dtype=torch.float64)
    p = fast._build_prepared()
    g = torch.Generator().manual_seed(3)
    v0 = (torch.rand(2, 23, generator=g, dtype=torch.float64) - 0.5).requires_grad_()
    drive = torch.rand(3, 2, 46, generator=g, dtype=torch.float64)
    drive[..., 23:] += 2.0  # denominators stay positive, as cm_t + gleak + conductances do
    leaves = (t.detach().clone().requires_grad_() for t in (p.syn, p.cm_t, p.gate, p.bias))
    inputs = (v0, drive.requires_grad_(), *leaves)
    assert torch.autograd.gradcheck(lambda *a: _LTCUnfold.apply(*a, 2), inputs)  # 2 unfolds


def test_unbatched_time_major_and_last_output_only() -> None:
    x = torch.rand(6, 80)
    ref, fast = pair()
    a, b = run_both(ref, fast, x, torch.rand(23), grad=True)
    assert max_diff(a, b) <= TOL
    ref, fast = pair(batch_first=False)
    a, b = run_both(ref, fast, torch.rand(6, 4, 80), torch.rand(4, 23), grad=True)
    assert max_diff(a, b) <= TOL
    ref, fast = pair(return_sequences=False)
    a, b = run_both(ref, fast, torch.rand(4, 6, 80), None, grad=True)
    assert a[0].shape == (4, 3) and max_diff(a, b) <= TOL


def test_fully_connected_wiring_and_no_input_mapping() -> None:
    ref = LTC(20, FullyConnected(10), input_mapping="linear", output_mapping="linear")
    fast = FastLTC(20, FullyConnected(10), input_mapping="linear", output_mapping="linear")
    fast.load_state_dict(ref.state_dict())
    a, b = run_both(ref, fast, torch.rand(3, 5, 20), torch.rand(3, 10), grad=True)
    assert max_diff(a, b) <= TOL


def test_timespans_use_ncps_own_forward() -> None:
    ref, fast = pair()
    x, ts = torch.rand(1, 5, 80), torch.rand(1, 5) + 0.5
    torch.testing.assert_close(fast(x, timespans=ts)[0], ref(x, timespans=ts)[0])


def test_state_dict_parameters_and_initialisation_are_ncps() -> None:
    torch.manual_seed(5)
    ref = LTC(80, make_wiring(ModelConfig()), batch_first=True)
    torch.manual_seed(5)
    fast = FastLTC(80, make_wiring(ModelConfig()), batch_first=True)
    assert list(ref.state_dict()) == list(fast.state_dict())
    assert [n for n, _ in ref.named_parameters()] == [n for n, _ in fast.named_parameters()]
    for (name, a), b in zip(ref.state_dict().items(), fast.state_dict().values(), strict=True):
        assert torch.equal(a, b), name  # the same random draws, in the same order
    assert next(iter(fast.state_dict())) == "rnn_cell.gleak"


@pytest.mark.parametrize("name", ["ncp", "rowwise"])
def test_models_use_the_fast_ltc_by_default_and_keep_their_keys(name: str) -> None:
    fast = build_model(ModelConfig(name=name))
    ref = build_model(ModelConfig(name=name, ltc_impl="ncps"))
    assert type(fast.rnn) is FastLTC and type(ref.rnn) is LTC
    assert list(fast.state_dict()) == list(ref.state_dict())


@pytest.mark.parametrize("cls", [NCPQNet, RowwiseQNet])
def test_whole_models_match_in_train_and_eval_mode(cls: type) -> None:
    ref = cls(ModelConfig(ltc_impl="ncps"))
    fast = cls(ModelConfig(ltc_impl="fast"))
    fast.load_state_dict(ref.state_dict())
    obs = torch.randint(0, 256, (4, 6, 85, 85), dtype=torch.uint8)
    state = torch.rand(4, ref.state_size)
    for train in (True, False):
        outs = []
        for model in (ref, fast):
            model.train(train)
            model.zero_grad()
            q, s = model(obs, state)
            (q.square().mean() + (s.mean() if s.numel() else 0.0)).backward()
            grads = [p.grad for p in model.parameters() if p.requires_grad]
            outs.append([q.detach(), s.detach(), *grads])
        assert max_diff(*outs) <= TOL


def test_cached_inference_constants_follow_weight_changes() -> None:
    """Without gradients the fast LTC reuses its prepared constants; in-place updates and
    load_state_dict must invalidate them."""
    ref, fast = pair()
    x = torch.rand(2, 1, 80)
    with torch.no_grad():
        fast(x)  # fills the cache
        for a, b in zip(ref.parameters(), fast.parameters(), strict=True):
            if a.requires_grad:
                a.mul_(1.1)
                b.mul_(1.1)
        torch.testing.assert_close(fast(x)[0], ref(x)[0], atol=TOL, rtol=0)
        other = LTC(80, make_wiring(ModelConfig()), batch_first=True)
        fast.load_state_dict(other.state_dict())
        torch.testing.assert_close(fast(x)[0], other(x)[0], atol=TOL, rtol=0)


def test_deep_copies_are_independent() -> None:
    _, fast = pair()
    x = torch.rand(2, 3, 80)
    with torch.no_grad():
        before = fast(x)[0]
        twin = copy.deepcopy(fast)
        for p in fast.parameters():
            if p.requires_grad:
                p.add_(0.5)
        torch.testing.assert_close(twin(x)[0], before)
        assert (fast(x)[0] - before).abs().max() > 1e-3


def _batch(b: int = 4, t: int = 5, state_size: int = 23) -> Batch:
    g = torch.Generator().manual_seed(4)
    return Batch(
        obs=torch.randint(0, 256, (b, t + 1, 85, 85), dtype=torch.uint8, generator=g),
        actions=torch.randint(0, 3, (b, t), generator=g),
        rewards=torch.randn(b, t, generator=g) * 0.1,
        terminated=torch.zeros(b, t, dtype=torch.bool),
        truncated=torch.zeros(b, t, dtype=torch.bool),
        mask=torch.ones(b, t, dtype=torch.bool),
        state=torch.zeros(b, state_size),
        first=torch.ones(b, dtype=torch.bool),
        weights=torch.ones(b),
        indices=torch.arange(b),
    )


def test_a_checkpoint_of_the_ncps_model_resumes_in_the_fast_one(tmp_path) -> None:
    """Model, target and Adam state written with ncps's LTC load into the fast LTC; the next update
    is the same in both."""
    cfg = LearnConfig(lr=1e-3)
    torch.manual_seed(7)
    old = DRQNLearner(NCPQNet(ModelConfig(ltc_impl="ncps")), cfg, burn_in=1)
    old.update(_batch())
    path = save_checkpoint(tmp_path / "ckpt.pt", **old.state_dict(), config={})
    new = DRQNLearner(NCPQNet(ModelConfig(ltc_impl="fast")), cfg, burn_in=1)
    new.load_state_dict(load_checkpoint(path))
    assert new.updates == old.updates == 1
    m_old, m_new = old.update(_batch()), new.update(_batch())
    assert abs(m_old["loss"] - m_new["loss"]) <= TOL
    for (name, a), b in zip(old.online.state_dict().items(), new.online.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, atol=TOL, rtol=0, msg=name)
