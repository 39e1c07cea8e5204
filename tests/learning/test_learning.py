"""n-step double-DQN targets by hand, the masked Huber loss, and the learner's update and target nets."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from common.config import LearnConfig, ModelConfig
from common.learning.drqn import DRQNLearner, compute_targets, drqn_loss, policy_state, train_mask
from common.learning.replay import Batch, seq_priority

# --------------------------------------------------------------------------- compute_targets


def q_next_for_hand_cases(b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Q at obs[1..5]: the target net says [100 j, j], the online net always prefers action 1.

    So the double-DQN bootstrap value V(obs[j]) is j, and the plain max is 100 j.
    """
    j = torch.arange(1, 6, dtype=torch.float32)
    q_target = torch.stack([100 * j, j], dim=-1).expand(b, 5, 2).clone()
    q_online = torch.tensor([0.0, 1.0]).expand(b, 5, 2).clone()
    return q_online, q_target


def hand_batch() -> dict[str, torch.Tensor]:
    f, t = False, True
    return {
        "rewards": torch.tensor([[1.0, 2, 3, 4, 5], [1, 2, 3, 0, 0], [1, 2, 3, 0, 0], [1, 2, 3, 4, 5]]),
        "terminated": torch.tensor([[f] * 5, [f, f, t, f, f], [f] * 5, [f, f, f, f, t]]),
        "truncated": torch.tensor([[f] * 5, [f] * 5, [f, f, t, f, f], [f] * 5]),
        "mask": torch.tensor([[t] * 5, [t, t, t, f, f], [t, t, t, f, f], [t] * 5]),
    }


def test_n_step_double_dqn_targets_by_hand() -> None:
    qo, qt = q_next_for_hand_cases(4)
    got = compute_targets(qo, qt, **hand_batch(), gamma=0.5, n_step=3, double=True)
    expected = torch.tensor(
        [
            # no end: t=0: 1 + .5*2 + .25*3 + .125*V(obs3)=3; t=3 stops at the sequence end:
            # 4 + .5*5 + .25*V(obs5)=5
            [3.125, 5.0, 6.875, 7.75, 7.5],
            # terminated at step 2: no bootstrap; padding gets 0
            [2.75, 3.5, 3.0, 0.0, 0.0],
            # truncated at step 2: bootstrap from obs[3] (V=3) with gamma^k, k = steps available
            [3.125, 4.25, 4.5, 0.0, 0.0],
            # terminated at the last step: windows reaching it stop there
            [3.125, 5.0, 6.25, 6.5, 5.0],
        ]
    )
    torch.testing.assert_close(got, expected)
    assert not got.requires_grad


def test_plain_max_one_step_and_long_n() -> None:
    qo, qt = q_next_for_hand_cases(4)
    plain = compute_targets(qo, qt, **hand_batch(), gamma=0.5, n_step=3, double=False)
    assert plain[0, 0].item() == pytest.approx(2.75 + 0.125 * 300)
    assert plain[0, 4].item() == pytest.approx(5 + 0.5 * 500)
    assert plain[1].tolist() == [2.75, 3.5, 3.0, 0.0, 0.0]  # no bootstrap: the Q-values do not matter
    one = compute_targets(qo, qt, **hand_batch(), gamma=0.5, n_step=1, double=True)
    torch.testing.assert_close(one[0], torch.tensor([1.5, 3.0, 4.5, 6.0, 7.5]))  # r_t + .5 * (t+1)
    long = compute_targets(qo, qt, **hand_batch(), gamma=0.5, n_step=10, double=True)
    assert long[0, 0].item() == pytest.approx(1 + 1 + 0.75 + 0.5 + 5 / 16 + 5 / 32)


def reference_targets(qo, qt, rewards, terminated, truncated, mask, gamma, n, double) -> np.ndarray:
    """Step-by-step loops, the definition in the docstring."""
    b, t = rewards.shape
    out = np.zeros((b, t))
    for i in range(b):
        for s in range(t):
            if not mask[i, s]:
                continue
            ret, k, stop_bootstrap = 0.0, 0, False
            for j in range(n):
                u = s + j
                if u >= t or not mask[i, u]:
                    break
                ret += gamma**j * rewards[i, u]
                k += 1
                if terminated[i, u]:
                    stop_bootstrap = True
                    break
                if truncated[i, u]:
                    break
            if not stop_bootstrap:
                row = s + k - 1  # q_next index of obs[s + k]
                a = int(np.argmax(qo[i, row])) if double else int(np.argmax(qt[i, row]))
                ret += gamma**k * qt[i, row, a]
            out[i, s] = ret
    return out


@pytest.mark.parametrize("seed", range(5))
def test_targets_match_the_step_by_step_definition(seed: int) -> None:
    rng = np.random.default_rng(seed)
    b, t, a = 16, 7, 3
    lengths = rng.integers(1, t + 1, size=b)
    mask = np.arange(t)[None] < lengths[:, None]
    kind = rng.integers(0, 3, size=b)  # 0: no end (only when unpadded), 1: terminated, 2: truncated
    kind[(lengths < t) & (kind == 0)] = 1
    terminated = np.zeros((b, t), bool)
    truncated = np.zeros((b, t), bool)
    terminated[np.arange(b), lengths - 1] = kind == 1
    truncated[np.arange(b), lengths - 1] = kind == 2
    rewards = rng.normal(size=(b, t)) * mask
    qo, qt = rng.normal(size=(b, t, a)), rng.normal(size=(b, t, a))
    for n, double in [(1, True), (3, True), (3, False), (9, True)]:
        got = compute_targets(
            torch.tensor(qo),
            torch.tensor(qt),
            torch.tensor(rewards, dtype=torch.float32),
            torch.tensor(terminated),
            torch.tensor(truncated),
            torch.tensor(mask),
            0.9,
            n,
            double,
        )
        want = reference_targets(qo, qt, rewards, terminated, truncated, mask, 0.9, n, double)
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-5)


def test_compute_targets_checks_shapes() -> None:
    qo, qt = q_next_for_hand_cases(4)
    with pytest.raises(ValueError, match=r"\[B, T, A\]"):
        compute_targets(qo[:, :4], qt[:, :4], **hand_batch(), gamma=0.5, n_step=3, double=True)


# --------------------------------------------------------------------------- test networks


class TableQNet(nn.Module):
    """Q(obs) = table[pixel (0, 0) of the frame] + state[:, 0]; the state passes through unchanged."""

    num_actions = 3

    def __init__(self, state_size: int = 1) -> None:
        super().__init__()
        self.state_size = state_size
        self.table = nn.Parameter(torch.zeros(256, 3))

    def initial_state(self, batch_size: int, device: torch.device | str | None = None) -> torch.Tensor:
        return torch.zeros(batch_size, self.state_size, device=device)

    def forward(self, obs: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = self.table[obs[:, :, 0, 0].long()]
        if self.state_size:
            q = q + state[:, :1, None]
        return q, state


class TinyGRUNet(nn.Module):
    """Mean pixel -> Linear -> BatchNorm -> GRU -> Linear, with the RecurrentQNet interface."""

    num_actions = 3

    def __init__(self, state_size: int = 5) -> None:
        super().__init__()
        self.state_size = state_size
        self.embed = nn.Linear(2, 8)
        self.norm = nn.BatchNorm1d(8)
        self.rnn = nn.GRU(8, state_size, batch_first=True)
        self.readout = nn.Linear(state_size, 3)

    def initial_state(self, batch_size: int, device: torch.device | str | None = None) -> torch.Tensor:
        return torch.zeros(batch_size, self.state_size, device=device)

    def forward(self, obs: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, t = obs.shape[:2]
        x = obs.float().div(255.0)
        feats = torch.stack([x.mean(dim=(2, 3)), x[:, :, 0, 0]], dim=-1)
        h = self.norm(self.embed(feats).reshape(b * t, 8)).reshape(b, t, 8)
        out, hn = self.rnn(torch.relu(h), state.unsqueeze(0).contiguous())
        return self.readout(out), hn[0]


def make_batch(
    b: int, t: int, frame: int = 4, state_size: int = 5, seed: int = 0, *, first: bool | None = None
) -> Batch:
    """A random but valid batch: each row is real up to a random length, ended by term/trunc."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(1, t + 1, (b,), generator=g)
    mask = torch.arange(t)[None] < lengths[:, None]
    end = torch.zeros(b, t, dtype=torch.bool)
    end[torch.arange(b), lengths - 1] = True
    end &= (lengths < t)[:, None] | (torch.rand(b, 1, generator=g) < 0.5)
    term_rows = torch.rand(b, 1, generator=g) < 0.5
    return Batch(
        obs=torch.randint(0, 256, (b, t + 1, frame, frame), dtype=torch.uint8, generator=g),
        actions=torch.randint(0, 3, (b, t), generator=g) * mask,
        rewards=torch.randn(b, t, generator=g) * mask,
        terminated=end & term_rows,
        truncated=end & ~term_rows,
        mask=mask,
        state=torch.randn(b, state_size, generator=g) * 0.1,
        first=torch.rand(b, generator=g) < 0.5 if first is None else torch.full((b,), first),
        weights=torch.rand(b, generator=g) * 0.5 + 0.5,
        indices=torch.arange(b),
    )


# --------------------------------------------------------------------------- drqn_loss


def table_batch(state: tuple[float, float] = (0.0, 0.0)) -> Batch:
    """Two rows, T=3. Frames carry distinct ids so each (row, step) has its own table row."""
    ids = torch.arange(8, dtype=torch.uint8).reshape(2, 4)
    f, t = False, True
    return Batch(
        obs=ids[:, :, None, None].expand(2, 4, 2, 2).contiguous(),
        actions=torch.tensor([[0, 1, 2], [2, 0, 0]]),
        rewards=torch.tensor([[1.0, 0.5, 2.0], [3.0, 0.2, 0.0]]),
        terminated=torch.tensor([[f, f, f], [f, t, f]]),
        truncated=torch.zeros(2, 3, dtype=torch.bool),
        mask=torch.tensor([[t, t, t], [t, t, f]]),
        state=torch.tensor([[state[0]], [state[1]]]),
        first=torch.tensor([False, True]),
        weights=torch.tensor([1.0, 0.5]),
        indices=torch.tensor([0, 1]),
    )


def test_loss_by_hand_masks_burn_in_padding_and_weights() -> None:
    """Zero Q everywhere, so targets are the rewards and the TD error is the reward.

    Row 0 (not first): burn-in t=0 is skipped, t=1,2 count: huber(0.5)=0.125, huber(2)=1.5.
    Row 1 (first, weight 0.5): t=0,1 count (t=2 is padding): huber(3)=2.5, huber(0.2)=0.02.
    loss = (0.125 + 1.5 + 0.5 * (2.5 + 0.02)) / 4 trained steps.
    """
    cfg = LearnConfig(gamma=0.5, n_step=1)
    net = TableQNet()
    loss, m = drqn_loss(net, TableQNet(), table_batch(), cfg, burn_in=1)
    assert loss.item() == pytest.approx((0.125 + 1.5 + 0.5 * 2.52) / 4)
    assert m["train_mask"].tolist() == [[False, True, True], [True, True, False]]
    torch.testing.assert_close(m["td"], torch.tensor([[0.0, 0.5, 2.0], [3.0, 0.2, 0.0]]))
    assert m["mean_q"].item() == 0.0
    assert m["mean_target"].item() == pytest.approx((0.5 + 2 + 3 + 0.2) / 4)
    loss.backward()
    # d loss / d Q(s_t, a_t) = -w * clip(td, -1, 1) / 4 at the trained steps only.
    grad = net.table.grad
    assert grad is not None
    assert grad[1, 1].item() == pytest.approx(-0.5 / 4) and grad[2, 2].item() == pytest.approx(-1 / 4)
    assert grad[4, 2].item() == pytest.approx(-0.5 / 4) and grad[5, 0].item() == pytest.approx(-0.5 * 0.2 / 4)
    assert grad[0].abs().sum() == 0 and grad[6].abs().sum() == 0  # burn-in and padding


def test_both_networks_start_from_the_stored_state() -> None:
    cfg = LearnConfig(gamma=0.5, n_step=1)
    online, target = TableQNet(), TableQNet()
    with torch.no_grad():
        target.table.fill_(1.0)
    _, m = drqn_loss(online, target, table_batch(state=(0.25, -0.5)), cfg, burn_in=1)
    # Q_online(s_t, a_t) is the row's state; 2 trained steps in each row.
    assert m["mean_q"].item() == pytest.approx((2 * 0.25 - 2 * 0.5) / 4)
    # Row 0, t=1: target = 0.5 + 0.5 * (1 + 0.25), so td = 1.125 - 0.25.
    assert m["td"][0, 1].item() == pytest.approx(0.5 + 0.5 * 1.25 - 0.25)


def test_loss_sets_train_and_eval_modes() -> None:
    online, target = TinyGRUNet(), TinyGRUNet()
    online.eval()
    target.train()
    drqn_loss(online, target, make_batch(4, 5), LearnConfig(), burn_in=2)
    assert online.training and not target.training


# --------------------------------------------------------------------------- DRQNLearner


def test_update_learns_a_fixed_batch() -> None:
    torch.manual_seed(0)
    cfg = LearnConfig(lr=1e-2, gamma=1e-6, n_step=1, target_period=1)  # ~no bootstrap: a regression
    learner = DRQNLearner(TinyGRUNet(), cfg, burn_in=1)
    batch = make_batch(8, 6)
    losses = [learner.update(batch)["loss"] for _ in range(150)]
    assert losses[-1] < 0.5 * losses[0]
    assert learner.updates == 150


def test_update_returns_metrics_and_priorities() -> None:
    torch.manual_seed(0)
    learner = DRQNLearner(TinyGRUNet(), LearnConfig(), burn_in=2, priority_eta=0.9)
    batch = make_batch(6, 5)
    out = learner.update(batch)
    for key in ("loss", "mean_q", "mean_target", "td_abs_mean", "grad_norm", "updates", "skipped"):
        assert isinstance(out[key], float) and math.isfinite(out[key]), key
    assert out["updates"] == 1.0 and out["skipped"] == 0.0
    assert out["td_abs"].shape == (6, 5) and out["priorities"].shape == (6,)
    tm = train_mask(batch, 2).numpy()
    assert (out["td_abs"][~tm] == 0).all()
    np.testing.assert_allclose(out["priorities"], seq_priority(out["td_abs"], tm, 0.9))


def test_gradients_are_clipped_to_the_global_norm() -> None:
    torch.manual_seed(0)
    learner = DRQNLearner(TinyGRUNet(), LearnConfig(grad_clip=1e-3), burn_in=1)
    out = learner.update(make_batch(6, 5))
    assert out["grad_norm"] > 1e-3  # reported before clipping
    total = torch.linalg.vector_norm(
        torch.stack([p.grad.norm() for p in learner.params if p.grad is not None])
    )
    assert all(p.grad is not None for p in learner.params)
    assert total.item() <= 1e-3 * 1.0001


def test_non_finite_loss_skips_the_step() -> None:
    torch.manual_seed(0)
    learner = DRQNLearner(TinyGRUNet(), LearnConfig(), burn_in=0)
    before = params(learner.online)
    batch = make_batch(4, 5)
    batch = batch._replace(rewards=torch.full_like(batch.rewards, float("nan")))
    out = learner.update(batch)
    assert out["skipped"] == 1.0 and learner.updates == 0 and learner.skipped == 1
    for p, q in zip(learner.online.parameters(), before, strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert all(p.grad is None for p in learner.params)


def params(net: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


def test_hard_target_copy_every_period() -> None:
    torch.manual_seed(0)
    learner = DRQNLearner(TinyGRUNet(), LearnConfig(target_update="hard", target_period=3), burn_in=1)
    assert all(
        p.data_ptr() != q.data_ptr()
        for p, q in zip(learner.online.parameters(), learner.target.parameters(), strict=True)
    )
    assert not any(p.requires_grad for p in learner.target.parameters())
    start = params(learner.target)
    batch = make_batch(4, 5)
    for _ in range(2):
        learner.update(batch)
        for p, s in zip(learner.target.parameters(), start, strict=True):
            torch.testing.assert_close(p, s)
    learner.update(batch)
    for p, q in zip(learner.target.parameters(), learner.online.parameters(), strict=True):
        torch.testing.assert_close(p, q)
    torch.testing.assert_close(learner.target.norm.running_mean, learner.online.norm.running_mean)


def test_soft_target_update_is_polyak_averaging() -> None:
    torch.manual_seed(0)
    tau = 0.25
    learner = DRQNLearner(TinyGRUNet(), LearnConfig(target_update="soft", target_tau=tau), burn_in=1)
    old = params(learner.target)
    learner.update(make_batch(4, 5))
    for p_t, p_o, p_old in zip(learner.target.parameters(), learner.online.parameters(), old, strict=True):
        torch.testing.assert_close(p_t, (1 - tau) * p_old + tau * p_o)
    torch.testing.assert_close(learner.target.norm.running_var, learner.online.norm.running_var)


def test_state_dict_round_trip_continues_identically() -> None:
    torch.manual_seed(0)
    cfg = LearnConfig(target_period=2)
    a = DRQNLearner(TinyGRUNet(), cfg, burn_in=1)
    for seed in range(3):
        a.update(make_batch(4, 5, seed=seed))
    b = DRQNLearner(TinyGRUNet(), cfg, burn_in=1)
    snapshot = a.state_dict()
    b.load_state_dict(snapshot)
    assert b.updates == 3
    batch = make_batch(4, 5, seed=9)
    out_a, out_b = a.update(batch), b.update(batch)
    assert out_a["loss"] == out_b["loss"] and b.updates == 4
    for p, q in zip(a.online.parameters(), b.online.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    # The snapshot is a copy: a's later update did not change it.
    assert snapshot["counters"]["updates"] == 3
    assert not torch.equal(snapshot["model_state"]["readout.weight"], a.online.readout.weight)
    published = policy_state(a.online)
    assert all(v.device.type == "cpu" and not v.requires_grad for v in published.values())


def test_resuming_takes_the_learning_rate_from_the_config_not_the_checkpoint() -> None:
    torch.manual_seed(0)
    a = DRQNLearner(TinyGRUNet(), LearnConfig(lr=1e-3), burn_in=1)
    a.update(make_batch(4, 5))
    b = DRQNLearner(TinyGRUNet(), LearnConfig(lr=2e-4, adam_eps=1e-6), burn_in=1)  # fine-tuning
    b.load_state_dict(a.state_dict())
    assert [(g["lr"], g["eps"]) for g in b.optimizer.param_groups] == [(2e-4, 1e-6)]
    assert b.optimizer.state_dict()["state"], "Adam's moments were not restored"


@pytest.mark.parametrize("name", ["gru", "ncp"])
def test_update_on_the_project_models(name: str) -> None:
    from common.agent.models import build_model  # here, so a broken models.py fails only this test

    torch.manual_seed(0)
    net = build_model(ModelConfig(name=name))
    learner = DRQNLearner(net, LearnConfig(), burn_in=1)
    batch = make_batch(2, 4, frame=85, state_size=net.state_size, seed=1)
    before = params(learner.online)
    out = learner.update(batch)
    assert out["updates"] == 1.0 and math.isfinite(out["loss"]) and out["priorities"].shape == (2,)
    changed = [not torch.equal(p, q) for p, q in zip(before, learner.online.parameters(), strict=True)]
    assert any(changed)
    # The target is an independent deep copy (a rebuild sharing an ncps wiring would double synapses).
    n_online = sum(p.numel() for p in learner.online.parameters() if p.requires_grad)
    n_target = sum(p.numel() for p in learner.target.parameters())
    assert n_online == sum(p.numel() for p in net.parameters() if p.requires_grad)
    assert n_target == sum(p.numel() for p in learner.online.parameters())


def _ltc_cell(net: nn.Module) -> Any:
    """The cell of an NCP head's LTC (ncps is untyped: Any)."""
    from ncps.torch import LTC

    rnn = net.rnn
    assert isinstance(rnn, LTC)
    return rnn.rnn_cell


@pytest.mark.parametrize("name", ["ncp", "rowwise"])
def test_clip_constraint_keeps_the_ltc_parameters_non_negative_after_every_update(name: str) -> None:
    """model.ltc_constraint = "clip" (the paper's Keras NonNeg): the raw parameters are used as they
    are and clipped at 0 after each step; "softplus" (ncps's default) maps them in the forward."""
    from common.agent.models import LTC_POSITIVE, build_model

    torch.manual_seed(0)
    net = build_model(ModelConfig(name=name, ltc_constraint="clip"))
    cell = _ltc_cell(net)
    assert not cell._implicit_param_constraints
    with torch.no_grad():  # push every positive parameter below 0 on half its entries
        for key in LTC_POSITIVE:
            cell._params[key].view(-1)[::2] = -0.5
    learner = DRQNLearner(net, LearnConfig(lr=1e-2), burn_in=1)
    learner.update(make_batch(2, 4, frame=85, state_size=net.state_size, seed=1))
    for key in LTC_POSITIVE:
        assert float(_ltc_cell(learner.online)._params[key].detach().min()) >= 0.0, key
    soft = _ltc_cell(build_model(ModelConfig(name=name)))
    assert soft._implicit_param_constraints and isinstance(soft.make_positive_fn, torch.nn.Softplus)
