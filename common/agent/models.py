"""The paper's agent: a small CNN feeding a recurrent head, read out as Q-values (a DRQN).

Every model maps uint8 frames ``[B, T, H, W]`` and a flat recurrent state ``[B, S]`` to Q-values
``[B, T, A]`` and the state after the last frame. The state is one flat float tensor for every head
(LSTM keeps ``h`` and ``c`` side by side) so that replay, the wire format and the actors never need
to know which head they carry.

BatchNorm: acting and target evaluation use ``eval()`` (the running statistics, which travel with the
weights as buffers); the learner's online network trains in ``train()`` mode, normalising with the
batch's own statistics and updating the running ones. See docs/architecture.md.
"""

from __future__ import annotations

import abc
import math
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from ncps.torch import LTC, CfC
from ncps.wirings import NCP
from torch import nn

from common.agent.cnn_pair import eval_features, fusable, paired_features
from common.agent.ltc import FastLTC
from common.config import Config, ModelConfig
from common.sequences import (
    NUM_ACTIONS,  # basic's; every builder takes ``num_actions`` (``cfg.env.num_actions``)
)

ACTION_NAMES = ("move_left", "move_right", "shoot")  # basic's
CNN_FEATURES = 80


class MaxPool2d(nn.MaxPool2d):
    """``nn.MaxPool2d`` that, when no gradient is needed (actors, the target network), takes the window
    maxima as two reductions over a reshaped view: the same values, faster on the CPU than
    max_pool2d's kernel, which also computes the argmax indices. When a gradient is needed it is
    ``nn.MaxPool2d`` itself, so training (the gradient goes to each window's first maximum) is unchanged.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k = self.kernel_size
        plain = (
            self.stride == k
            and self.padding == 0
            and self.dilation == 1
            and not self.ceil_mode
            and not self.return_indices
            and x.dim() == 4
        )
        if not isinstance(k, int) or not plain or (torch.is_grad_enabled() and x.requires_grad):
            pooled: torch.Tensor = super().forward(x)
            return pooled
        n, c, h, w = x.shape
        ho, wo = h // k, w // k
        if h != ho * k or w != wo * k:
            x = x[:, :, : ho * k, : wo * k]  # floor mode drops the last partial windows
        return x.reshape(n, c, ho * k, wo, k).amax(-1).view(n, c, ho, k, wo).amax(3)


class _FrameConvGrad(torch.autograd.Function):
    """``conv2d`` of input frames (which need no gradient) whose weight gradient is one batched matmul
    over the unfolded patches: on the CPU faster than the convolution backward for this 1-channel,
    10-filter layer, and closer to the exact sum (against a float64 reference). The forward is
    ``F.conv2d`` itself."""

    @staticmethod
    def forward(
        ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, stride: Any
    ) -> torch.Tensor:
        ctx.save_for_backward(x)
        ctx.kernel = tuple(weight.shape[2:])
        ctx.stride = stride
        return F.conv2d(x, weight, bias, stride=stride)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        (x,) = ctx.saved_tensors
        n, out = grad.shape[:2]
        patches = F.unfold(x, ctx.kernel, stride=ctx.stride)  # [N, C * kh * kw, L]
        g = grad.reshape(n, out, -1)
        grad_w = torch.bmm(g, patches.transpose(1, 2)).sum(0).view(out, x.shape[1], *ctx.kernel)
        return None, grad_w, g.sum(dim=(0, 2)), None


class FrameConv2d(nn.Conv2d):
    """The first convolution: ``nn.Conv2d`` (same parameters and state_dict) that takes the fast,
    more exact weight-gradient path of :class:`_FrameConvGrad` when its input needs no gradient."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        plain = (
            self.bias is None
            or x.requires_grad
            or not torch.is_grad_enabled()
            or not self.weight.requires_grad
            or self.groups != 1
            or self.padding != (0, 0)
            or self.dilation != (1, 1)
            or self.padding_mode != "zeros"
        )
        if plain:
            return super().forward(x)
        # torch's autograd.Function.apply is untyped
        out: torch.Tensor = _FrameConvGrad.apply(  # type: ignore[no-untyped-call]
            x, self.weight, self.bias, self.stride
        )
        return out


class PaperCNN(nn.Module):
    """Conv(10, 3x3, stride 2) -> MaxPool 3 -> ReLU -> BN; Conv(20, 3x3) -> MaxPool 5 -> ReLU -> BN.

    An 85x85 frame becomes 20 maps of 2x2 = 80 features.
    """

    def __init__(self, frame_size: int = 85) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            FrameConv2d(1, 10, kernel_size=3, stride=2),
            MaxPool2d(3),
            nn.ReLU(),
            nn.BatchNorm2d(10),
            nn.Conv2d(10, 20, kernel_size=3),
            nn.MaxPool2d(5),  # on 12x12 maps the plain kernel is as fast
            nn.ReLU(),
            nn.BatchNorm2d(20),
        )
        with torch.no_grad():
            self.out_shape = tuple(self.layers(torch.zeros(1, 1, frame_size, frame_size)).shape[1:])
        self.out_features = math.prod(self.out_shape)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 [N, H, W] -> feature maps [N, C, h, w] (in the weights' float type)."""
        if (
            not self.training
            and not torch.is_grad_enabled()
            and frames.device.type == "cpu"
            and fusable(self, frames.shape[-1])
        ):
            return eval_features(self, frames).view(frames.shape[0], *self.out_shape)
        first = self.layers[0]
        assert isinstance(first, nn.Conv2d)
        x = frames.unsqueeze(1).to(first.weight.dtype).div_(255.0)
        maps: torch.Tensor = self.layers(x)
        return maps


def make_wiring(cfg: ModelConfig, num_actions: int = NUM_ACTIONS) -> NCP:
    """A fresh NCP wiring with one motor neuron per action (never share one between modules: ncps
    would double its synapses)."""
    return NCP(
        inter_neurons=cfg.inter_neurons,
        command_neurons=cfg.command_neurons,
        motor_neurons=num_actions,
        sensory_fanout=cfg.sensory_fanout,
        inter_fanout=cfg.inter_fanout,
        recurrent_command_synapses=cfg.recurrent_command_synapses,
        motor_fanin=cfg.motor_fanin,
        seed=cfg.wiring_seed,
    )


class RecurrentQNet(nn.Module, abc.ABC):
    """CNN + recurrent head. Subclasses implement :meth:`head`."""

    def __init__(self, frame_size: int, state_size: int, num_actions: int = NUM_ACTIONS) -> None:
        super().__init__()
        self.num_actions = num_actions
        self.cnn = PaperCNN(frame_size)
        self.frame_size = frame_size
        self.state_size = state_size

    def initial_state(self, batch_size: int, device: torch.device | str | None = None) -> torch.Tensor:
        return torch.zeros(batch_size, self.state_size, device=device)

    @abc.abstractmethod
    def head(
        self, features: torch.Tensor, maps: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """features [B, T, F] (maps: the same as [B*T, C, h, w]), state [B, S] -> (q, state)."""

    def forward(self, obs: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs uint8 [B, T, H, W], state [B, S] -> (q [B, T, A], state [B, S])."""
        if obs.dim() != 4:
            raise ValueError(f"obs must be [B, T, H, W], got shape {tuple(obs.shape)}")
        b, t = obs.shape[:2]
        if state.shape != (b, self.state_size):
            raise ValueError(f"state must be {(b, self.state_size)}, got {tuple(state.shape)}")
        maps = self.cnn(obs.reshape(b * t, *obs.shape[2:]))
        features = maps.reshape(b, t, -1)
        return self.head(features, maps, state)

    def forward_with_target(
        self, target: RecurrentQNet, obs: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The learner's two forwards on one batch: this (online) network's Q [B, T, A], recorded for
        autograd in its current mode, and ``target``'s (a network of the same kind) without a gradient.

        On the CPU the two CNNs run as one pass (:func:`~common.agent.cnn_pair.paired_features`) and two fast
        LTC heads as one solver loop (:meth:`~common.agent.ltc.FastLTC.forward_pair`): the same values and
        gradients as :meth:`forward` on each, in about a third of the time."""
        if obs.dim() != 4:
            raise ValueError(f"obs must be [B, T, H, W], got shape {tuple(obs.shape)}")
        b, t = obs.shape[:2]
        if state.shape != (b, self.state_size):
            raise ValueError(f"state must be {(b, self.state_size)}, got {tuple(state.shape)}")
        frames = obs.reshape(b * t, *obs.shape[2:])
        if (
            obs.device.type == "cpu"
            and fusable(self.cnn, self.frame_size)
            and fusable(target.cnn, self.frame_size)
        ):
            features, target_features = paired_features(self.cnn, target.cnn, frames)
            features, target_features = features.view(b, t, -1), target_features.view(b, t, -1)
        else:
            features = self.cnn(frames).reshape(b, t, -1)
            with torch.no_grad():
                target_features = target.cnn(frames).reshape(b, t, -1)
        rnn, target_rnn = getattr(self, "rnn", None), getattr(target, "rnn", None)
        if (
            isinstance(rnn, FastLTC)
            and isinstance(target_rnn, FastLTC)
            and not isinstance(self, RowwiseQNet)
            and rnn.pairs_with(target_rnn)
        ):
            return rnn.forward_pair(target_rnn, features, target_features, state)
        maps_shape = (b * t, *self.cnn.out_shape)
        q, _ = self.head(features, features.reshape(maps_shape), state)
        with torch.no_grad():
            q_target, _ = target.head(target_features, target_features.reshape(maps_shape), state)
        return q, q_target

    def trainable_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    @torch.no_grad()
    def apply_constraints(self) -> None:
        """After each optimiser step: clip the LTC's positive parameters at 0 where they are used raw
        (``model.ltc_constraint = "clip"``, the paper's Keras NonNeg); softplus needs nothing."""
        for module in self.modules():
            if isinstance(module, LTC) and not module.rnn_cell._implicit_param_constraints:
                for name in LTC_POSITIVE:
                    # in place: bumps the version FastLTC caches on
                    module.rnn_cell._params[name].clamp_(min=0.0)


# The LTC parameters that must stay non-negative: softplus'd each forward, or clipped after each step.
LTC_POSITIVE = ("w", "sensory_w", "cm", "gleak")


def make_ltc(cfg: ModelConfig, in_features: int, wiring: NCP) -> LTC:
    """The LTC of ``cfg.ltc_impl``: :class:`~common.agent.ltc.FastLTC` or ncps's reference (same state_dict),
    its positive parameters softplus'd (ncps's torch default) or clipped (the paper's Keras NonNeg)."""
    cls = FastLTC if cfg.ltc_impl == "fast" else LTC
    softplus = cfg.ltc_constraint == "softplus"  # clip: ncps's initial ranges are >= 0 already
    return cls(
        in_features,
        wiring,
        batch_first=True,
        ode_unfolds=cfg.ode_unfolds,
        implicit_param_constraints=softplus,
    )


class NCPQNet(RecurrentQNet):
    """LTC neurons in the NCP wiring; the motor neurons (one per action, affine-mapped) are the Q-values."""

    def __init__(self, cfg: ModelConfig, frame_size: int = 85, num_actions: int = NUM_ACTIONS) -> None:
        wiring = make_wiring(cfg, num_actions)
        super().__init__(frame_size, wiring.units, num_actions)
        self.rnn = make_ltc(cfg, self.cnn.out_features, wiring)

    def head(
        self, features: torch.Tensor, maps: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        q, state = self.rnn(features, state)
        return q, state


class CfCQNet(RecurrentQNet):
    """Closed-form continuous-time cells in the same NCP wiring, with a per-motor affine readout."""

    def __init__(self, cfg: ModelConfig, frame_size: int = 85, num_actions: int = NUM_ACTIONS) -> None:
        wiring = make_wiring(cfg, num_actions)
        super().__init__(frame_size, wiring.units, num_actions)
        self.rnn = CfC(self.cnn.out_features, wiring, batch_first=True)
        self.scale = nn.Parameter(torch.ones(num_actions))
        self.bias = nn.Parameter(torch.zeros(num_actions))

    def head(
        self, features: torch.Tensor, maps: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        out, state = self.rnn(features, state)
        return out * self.scale + self.bias, state


class TorchRNNQNet(RecurrentQNet):
    """An LSTM, GRU or Elman RNN head with a linear Q readout."""

    cells: ClassVar[dict[str, type[nn.LSTM] | type[nn.GRU] | type[nn.RNN]]] = {
        "lstm": nn.LSTM,
        "gru": nn.GRU,
        "rnn": nn.RNN,
    }

    def __init__(
        self, kind: str, hidden_size: int, frame_size: int = 85, num_actions: int = NUM_ACTIONS
    ) -> None:
        self.kind = kind
        self.hidden_size = hidden_size
        super().__init__(frame_size, 2 * hidden_size if kind == "lstm" else hidden_size, num_actions)
        self.rnn = self.cells[kind](self.cnn.out_features, hidden_size, batch_first=True)
        self.readout = nn.Linear(hidden_size, num_actions)

    def head(
        self, features: torch.Tensor, maps: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        h0 = state.unsqueeze(0).contiguous()
        if self.kind == "lstm":
            hc = (h0[..., : self.hidden_size].contiguous(), h0[..., self.hidden_size :].contiguous())
            out, (h, c) = self.rnn(features, hc)
            new_state = torch.cat([h[0], c[0]], dim=-1)
        else:
            out, h = self.rnn(features, h0)
            new_state = h[0]
        return self.readout(out), new_state


class RowwiseQNet(RecurrentQNet):
    """The published agent: an LTC run across the 2 feature rows of each frame, stateless over time."""

    def __init__(self, cfg: ModelConfig, frame_size: int = 85, num_actions: int = NUM_ACTIONS) -> None:
        super().__init__(frame_size, 0, num_actions)
        c, h, w = self.cnn.out_shape
        self.rows, self.row_features = h, w * c
        self.rnn = make_ltc(cfg, self.row_features, make_wiring(cfg, num_actions))

    def head(
        self, features: torch.Tensor, maps: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, t = features.shape[:2]
        rows = maps.permute(0, 2, 3, 1).reshape(b * t, self.rows, self.row_features)
        out, _ = self.rnn(rows)
        return out[:, -1].reshape(b, t, self.num_actions), state


def _rnn_head_params(kind: str, h: int, n_in: int = CNN_FEATURES, num_actions: int = NUM_ACTIONS) -> int:
    gates = {"lstm": 4, "gru": 3, "rnn": 1}[kind]
    return gates * (n_in * h + h * h + 2 * h) + h * num_actions + num_actions


def matched_hidden_size(kind: str, target_params: int, num_actions: int = NUM_ACTIONS) -> int:
    """The hidden size whose head (``num_actions`` outputs) has the trainable-parameter count closest
    to ``target_params``."""
    return min(
        range(1, 512),
        key=lambda h: abs(_rnn_head_params(kind, h, num_actions=num_actions) - target_params),
    )


def ncp_head_params(cfg: ModelConfig, num_actions: int = NUM_ACTIONS) -> int:
    rnn = LTC(CNN_FEATURES, make_wiring(cfg, num_actions), ode_unfolds=cfg.ode_unfolds)
    return sum(p.numel() for p in rnn.parameters() if p.requires_grad)


def build_model(cfg: ModelConfig, frame_size: int = 85, num_actions: int = NUM_ACTIONS) -> RecurrentQNet:
    """Build the named model with one Q-value per action (the scenario's: ``cfg.env.num_actions``;
    the default is basic's 3). Heads other than ncp/cfc/rowwise are sized to match the ncp head of
    the same ``num_actions``."""
    if cfg.name == "ncp":
        return NCPQNet(cfg, frame_size, num_actions)
    if cfg.name == "cfc":
        return CfCQNet(cfg, frame_size, num_actions)
    if cfg.name == "rowwise":
        return RowwiseQNet(cfg, frame_size, num_actions)
    hidden = cfg.hidden_size or matched_hidden_size(cfg.name, ncp_head_params(cfg, num_actions), num_actions)
    return TorchRNNQNet(cfg.name, hidden, frame_size, num_actions)


def model_for(cfg: Config) -> RecurrentQNet:
    """The model a whole :class:`~common.config.Config` asks for: its head, frame size and the
    scenario's action count."""
    return build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions)


HEAD_DESCRIPTIONS = {
    "ncp": "LTC, NCP 12 inter/8 command/{motor} motor",
    "cfc": "CfC, same NCP wiring",
    "lstm": "LSTM",
    "gru": "GRU",
    "rnn": "Elman RNN",
    "rowwise": "LTC over 2 feature rows (published)",
}


def synapse_count(model: RecurrentQNet) -> int | str:
    """Synapses of a wired head (sensory + inter-neuron), or '-' for a dense head."""
    cell = getattr(getattr(model, "rnn", None), "rnn_cell", None)
    wiring = getattr(cell, "_wiring", None) or getattr(getattr(model, "rnn", None), "_wiring", None)
    if wiring is None:
        return "-"
    return int(abs(wiring.adjacency_matrix).sum() + abs(wiring.sensory_adjacency_matrix).sum())


ParameterRow = tuple[str, str, int, int, int, int, int | str]


def parameter_table(
    cfg: ModelConfig, frame_size: int = 85, num_actions: int = NUM_ACTIONS
) -> list[ParameterRow]:
    """Rows of (model, head, state size, CNN, head, total trainable parameters, synapses)."""
    rows: list[ParameterRow] = []
    for name in ("ncp", "cfc", "lstm", "gru", "rnn", "rowwise"):
        model = build_model(cfg.model_copy(update={"name": name}), frame_size, num_actions)
        cnn = sum(p.numel() for p in model.cnn.parameters() if p.requires_grad)
        total = model.trainable_parameters()
        head = HEAD_DESCRIPTIONS[name].format(motor=num_actions)
        if isinstance(model, TorchRNNQNet):
            head = f"{head}({model.hidden_size})"
        rows.append((name, head, model.state_size, cnn, total - cnn, total, synapse_count(model)))
    return rows


def state_dict_to_numpy(state: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """A state_dict as numpy arrays (the wire format's tensors), copied off the live model."""
    return {k: v.detach().cpu().numpy().copy() for k, v in state.items()}


def state_dict_from_numpy(tensors: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.array(v, copy=True)) for k, v in tensors.items()}
