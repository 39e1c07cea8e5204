"""The DRQN update on replayed sequences: n-step double-DQN targets, a masked Huber loss, the learner.

Pure functions plus one small class; no Zenoh, no globals. The learner service receives sequences,
samples a :class:`~common.learning.replay.Batch` and calls :meth:`DRQNLearner.update`.

Per sequence (R2D2, Kapturowski et al. 2019): both networks start from the stored actor state and
run over all ``T + 1`` observations; the first ``burn_in`` steps only warm up the recurrent state
(they are trained when the sequence starts at the episode start, since there the stored state is
the true initial state). Gradients flow through the whole window, burn-in included; only the loss
ignores the burn-in steps.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any, Generic, TypeVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.config import LearnConfig
from common.learning.replay import Batch, seq_priority

# Float metrics returned by DRQNLearner.update (besides the arrays 'td_abs' and 'priorities').
METRIC_KEYS = ("loss", "mean_q", "mean_target", "td_abs_mean", "grad_norm", "updates", "skipped")


def compute_targets(
    q_online_next: torch.Tensor,
    q_target_next: torch.Tensor,
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    mask: torch.Tensor,
    gamma: float,
    n_step: int,
    double: bool = True,
) -> torch.Tensor:
    """n-step (double) DQN targets for every step of a batch of sequences, ``[B, T]``.

    ``q_*_next[:, j]`` ``[B, T, A]`` are the Q-values at ``obs[j + 1]`` (the networks' outputs over
    ``obs[1:]``); ``rewards``, ``terminated``, ``truncated``, ``mask`` are ``[B, T]``. For step ``t``
    let ``k <= n_step`` be the steps available: the window stops after a terminated or truncated
    step, at a padded step and at the sequence end. Then

        target_t = sum_{j<k} gamma^j r_{t+j} + gamma^k * V(obs[t+k])   (no V after a terminated step)

    with ``V(o) = Q_target(o, argmax_a Q_online(o, a))`` when ``double`` else ``max_a Q_target(o, a)``.
    Padded steps get target 0. The result carries no gradient.
    """
    if n_step < 1:
        raise ValueError(f"n_step must be >= 1, got {n_step}")
    b, t = rewards.shape
    if q_target_next.shape[:2] != (b, t) or q_online_next.shape != q_target_next.shape:
        raise ValueError(
            f"q_*_next must be [B, T, A] = [{b}, {t}, A], got {tuple(q_online_next.shape)} and "
            f"{tuple(q_target_next.shape)}"
        )
    with torch.no_grad():
        n = n_step
        dtype = q_target_next.dtype if q_target_next.is_floating_point() else torch.float32
        r = F.pad(rewards.to(dtype), (0, n))
        term = F.pad(terminated.bool(), (0, n))
        trunc = F.pad(truncated.bool(), (0, n))
        valid = F.pad(mask.bool(), (0, n))
        ret = torch.zeros(b, t, dtype=dtype, device=rewards.device)
        k = torch.zeros(b, t, dtype=torch.long, device=rewards.device)
        no_bootstrap = torch.zeros(b, t, dtype=torch.bool, device=rewards.device)
        alive = mask.bool().clone()
        discount = 1.0
        for j in range(n):
            active = alive & valid[:, j : j + t]
            ret += torch.where(active, discount * r[:, j : j + t], 0.0)
            k += active.long()
            no_bootstrap |= active & term[:, j : j + t]
            alive = active & ~(term[:, j : j + t] | trunc[:, j : j + t])
            discount *= gamma
        if double:
            a_star = q_online_next.argmax(dim=-1, keepdim=True)
            values = q_target_next.gather(-1, a_star).squeeze(-1)
        else:
            values = q_target_next.max(dim=-1).values
        steps = torch.arange(t, device=rewards.device).expand(b, t)
        boot_index = (steps + k - 1).clamp(min=0)  # obs[t + k] is q_next[:, t + k - 1]
        boot = values.to(dtype).gather(1, boot_index)
        use = (k > 0) & ~no_bootstrap
        ret += torch.where(use, torch.pow(torch.full_like(ret, gamma), k.to(dtype)) * boot, 0.0)
        return torch.where(mask.bool(), ret, 0.0)


def online_and_target_q(
    online: nn.Module, target: nn.Module, obs: torch.Tensor, state: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Both networks' Q-values on one batch: the online network's recorded for autograd, the target's
    without a gradient. A :class:`~common.agent.models.RecurrentQNet` pair runs as one fused pass
    (``forward_with_target``); any other network pair runs one after the other."""
    pair = getattr(online, "forward_with_target", None)
    if pair is not None and type(target) is type(online):
        both: tuple[torch.Tensor, torch.Tensor] = pair(target, obs, state)
        return both
    q, _ = online(obs, state)
    with torch.no_grad():
        q_target, _ = target(obs, state)
    return q, q_target


def train_mask(batch: Batch, burn_in: int) -> torch.Tensor:
    """Steps that enter the loss ``[B, T]``: real steps past the burn-in, or all real steps of a
    sequence that starts at the episode start."""
    t = batch.mask.shape[1]
    past_burn_in = torch.arange(t, device=batch.mask.device) >= burn_in
    return batch.mask & (past_burn_in.unsqueeze(0) | batch.first.unsqueeze(1))


def drqn_loss(
    online: nn.Module, target: nn.Module, batch: Batch, cfg: LearnConfig, burn_in: int
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The importance-weighted Huber TD loss of one batch.

    Returns ``(loss, metrics)``; metrics (all detached): ``loss``, ``mean_q`` and ``mean_target``
    (over trained steps), ``td`` the signed per-step TD errors ``[B, T]`` (0 where not trained) and
    ``train_mask`` ``[B, T]``. The loss is ``sum_{b,t} w_b * m_bt * huber_bt / sum m``: every trained
    step counts the same, scaled by its sequence's importance weight.
    """
    t = batch.actions.shape[1]
    if batch.obs.shape[1] != t + 1:
        raise ValueError(f"batch.obs must hold T+1 = {t + 1} frames, got {batch.obs.shape[1]}")
    online.train()
    target.eval()
    q, q_target = online_and_target_q(online, target, batch.obs, batch.state)  # [B, T+1, A] each
    q_taken = q[:, :t].gather(-1, batch.actions.long().unsqueeze(-1)).squeeze(-1)
    targets = compute_targets(
        q[:, 1:].detach(),
        q_target[:, 1:],
        batch.rewards,
        batch.terminated,
        batch.truncated,
        batch.mask,
        gamma=cfg.gamma,
        n_step=cfg.n_step,
        double=cfg.double_dqn,
    )
    m = train_mask(batch, burn_in)
    mf = m.to(q_taken.dtype)
    count = mf.sum().clamp(min=1.0)
    huber = F.smooth_l1_loss(q_taken, targets, reduction="none")
    loss = (huber * mf * batch.weights.to(q_taken.dtype).unsqueeze(1)).sum() / count
    td = ((targets - q_taken) * mf).detach()
    metrics = {
        "loss": loss.detach(),
        "mean_q": (q_taken.detach() * mf).sum() / count,
        "mean_target": (targets * mf).sum() / count,
        "td": td,
        "train_mask": m,
    }
    return loss, metrics


Net = TypeVar("Net", bound=nn.Module)


class DRQNLearner(Generic[Net]):
    """Online network, target network, Adam and the update counter.

    The target network is a ``copy.deepcopy`` of the online one (never a rebuild that shares an ncps
    wiring object: that silently doubles its synapses), refreshed by a hard copy every
    ``target_period`` updates or by Polyak averaging with ``target_tau`` after each update.
    """

    def __init__(
        self,
        online: Net,
        cfg: LearnConfig,
        burn_in: int,
        priority_eta: float = 0.9,
        device: torch.device | str | None = None,
    ) -> None:
        self.cfg = cfg
        self.burn_in = burn_in
        self.priority_eta = priority_eta
        if device is None:
            device = next(online.parameters()).device
        self.device = torch.device(device)
        self.online = online.to(self.device)
        self.target = copy.deepcopy(self.online)
        self._constrain = getattr(self.online, "apply_constraints", None)
        self.target.requires_grad_(False)
        self.target.eval()
        self.params = [p for p in self.online.parameters() if p.requires_grad]
        # fused: one kernel per parameter instead of a dozen
        self._fused = self.device.type in ("cpu", "cuda")
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr, eps=cfg.adam_eps, fused=self._fused or None)
        self.updates = 0  # optimiser steps taken
        self.skipped = 0  # updates refused because the loss or gradient was not finite

    def update(self, batch: Batch) -> dict[str, Any]:
        """One gradient step on ``batch``.

        Returns the floats named in :data:`METRIC_KEYS` plus numpy arrays ``td_abs`` ``[B, T]`` (0
        where not trained) and ``priorities`` ``[B]`` (:func:`~common.learning.replay.seq_priority`, for
        ``replay.update_priorities(batch.indices, ...)``), and ``nonfinite`` ``[B]``, the sequences whose
        TD errors are not finite. A non-finite loss, gradient norm or TD error (a target or a Q-value)
        skips the optimiser step (counted in ``skipped``) instead of writing NaN into the weights; the
        priorities of the non-finite sequences are 0 there, for the caller to drop them.
        """
        batch = batch.to(self.device)
        loss, m = drqn_loss(self.online, self.target, batch, self.cfg, self.burn_in)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]  # torch's Tensor.backward is untyped
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.cfg.grad_clip)
        td_abs_t = m["td"].abs()
        rows_ok = torch.isfinite(td_abs_t).all(dim=1)  # a non-finite target or Q-value, by sequence
        # one device sync for the three checks: the loss, the gradient, every sequence's TD errors
        finite = bool((torch.isfinite(loss) & torch.isfinite(grad_norm) & rows_ok.all()).item())
        if finite:
            self.optimizer.step()
            if self._constrain is not None:  # the LTC's clip constraint (model.ltc_constraint = "clip")
                self._constrain()
            self.updates += 1
            self._update_target()
        else:
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped += 1
        td_abs = td_abs_t.cpu().numpy()
        mask = m["train_mask"].cpu().numpy()
        count = max(int(mask.sum()), 1)
        nonfinite = np.zeros(td_abs.shape[0], dtype=bool) if finite else ~np.isfinite(td_abs).all(axis=1)
        if nonfinite.any():
            td_abs = np.where(nonfinite[:, None], np.float32(0.0), td_abs)  # priority 0: to be dropped
        priorities = seq_priority(td_abs, mask, self.priority_eta)
        return {
            "loss": float(m["loss"]),
            "mean_q": float(m["mean_q"]),
            "mean_target": float(m["mean_target"]),
            "td_abs_mean": float(td_abs.sum() / count),
            "grad_norm": float(grad_norm),
            "updates": float(self.updates),
            "skipped": float(not finite),
            "td_abs": td_abs,
            "priorities": priorities,
            "nonfinite": nonfinite,
        }

    @torch.no_grad()
    def _update_target(self) -> None:
        if self.cfg.target_update == "hard":
            if self.updates % self.cfg.target_period == 0:
                self.target.load_state_dict(self.online.state_dict())
            return
        tau = self.cfg.target_tau
        for p_t, p_o in zip(self.target.parameters(), self.online.parameters(), strict=True):
            p_t.lerp_(p_o, tau)
        for b_t, b_o in zip(self.target.buffers(), self.online.buffers(), strict=True):
            b_t.copy_(b_o)  # BatchNorm running statistics follow the online network

    def state_dict(self) -> dict[str, Any]:
        """A snapshot (deep copies on the CPU) in the keyword arguments of
        :func:`~common.learning.checkpoint.save_checkpoint` (add ``config``).

        Copies, because torch's own state dicts alias the live tensors: a snapshot saved in another
        thread, or loaded into a second learner, would otherwise change under later updates (Adam's
        ``load_state_dict`` keeps tensors that already sit on the right device and dtype).
        """
        return {
            "model_state": policy_state(self.online),
            "target_state": policy_state(self.target),
            "optimizer_state": _cpu_copy(self.optimizer.state_dict()),
            "counters": {"updates": self.updates, "skipped_updates": self.skipped},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore from :meth:`state_dict` or a loaded checkpoint (extra keys such as config are ignored)."""
        self.online.load_state_dict(state["model_state"])
        self.target.load_state_dict(state["target_state"])
        self.optimizer.load_state_dict(_cpu_copy(state["optimizer_state"]))  # never alias the caller's
        for group in self.optimizer.param_groups:  # the config, not the checkpoint, sets these on resume
            group["lr"], group["eps"] = self.cfg.lr, self.cfg.adam_eps
            group["fused"] = self._fused or None  # this device's choice, whatever the checkpoint's
        counters = state.get("counters", {})
        self.updates = int(counters.get("updates", 0))
        self.skipped = int(counters.get("skipped_updates", 0))


def policy_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """A detached CPU copy of ``model``'s state_dict: what is published to actors."""
    return {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}


def _cpu_copy(x: Any) -> Any:
    """Deep-copy a nest of dicts/lists with every tensor cloned to the CPU."""
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", copy=True)
    if isinstance(x, dict):
        return {k: _cpu_copy(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return type(x)(_cpu_copy(v) for v in x)
    return copy.deepcopy(x)
