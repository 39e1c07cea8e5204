"""A fast LTC: ``ncps.torch.LTC`` with the same parameters, the same maths and a fused ODE solver.

:class:`FastLTC` subclasses ncps's :class:`~ncps.torch.LTC`, so it owns the very same ``rnn_cell``
(an ncps ``LTCCell``): the same parameters, registered in the same order and initialised from the same
random draws, the same ``state_dict`` keys (``rnn_cell.gleak`` ... ``rnn_cell.output_b``), hence the
same checkpoints, wire format and optimiser state. Only ``forward`` is replaced. For ``x [B, T, F]``
and ``hx [B, S]`` it returns ``(readout [B, T, motor], hx [B, S])`` equal to ncps's up to float
rounding (tests/agent/test_ltc.py checks outputs and gradients against ncps on identical weights).

Where the time goes in ncps (per step: softplus of every positive parameter, the sensory synapses
recomputed, then per ODE unfold a dense ``[B, S, S]`` sigmoid, two masked products and two reductions),
and what replaces it here:

* **Once per forward**: the positive parameters (softplus under ``implicit_param_constraints``), the
  wiring masks as index lists of the synapses that exist (67 recurrent and 320 sensory of the
  23 x 23 and 80 x 23 matrices for the paper's NCP), the masked ``w * erev`` products, and the
  sensory synapses of *all* ``T`` steps in one batched pass (they depend only on the inputs).
* **Per unfold**, in matmul form over the ``K`` existing synapses only (no ``B x S x S`` tensor)::

      z   = v @ G + b              G [S, K]: one-hot of each synapse's source neuron, times sigma;
                                   b = -sigma * mu            (sigma * (v_src - mu))
      s   = sigmoid(z)             [B, K]
      nd  = [s, v] @ W + c_t       W [K + S, 2S]: each synapse's w*erev and w into its target
                                   neuron's numerator / denominator column, and cm_t on the
                                   diagonal of the numerator; c_t the step's sensory terms,
                                   gleak * vleak and cm_t + gleak + epsilon
      v'  = nd[:, :S] / nd[:, S:]

  four tensor operations, written into preallocated buffers.
* **Backward** is hand-written (:class:`_LTCUnfold`): five operations per unfold going back in time,
  and the parameter gradients as three matmuls over all unfolds at once at the end. The parameter
  gradients then flow back through the once-per-forward preparation by ordinary autograd.
* The loops run as TorchScript (compiled on first use; plain Python where TorchScript is missing or
  ``PYTORCH_JIT=0``). Without gradients (actors, the target network) the whole forward is one scripted
  function (:func:`_infer`, the input mapping folded into the sensory synapses) whose constants are
  cached until a parameter changes: an in-place update or ``load_state_dict`` bumps a version.

Not covered by the fast path (delegated to ncps's own forward): ``timespans`` (ncps's batched
timespans are broken upstream anyway) and ``mixed_memory=True``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, NamedTuple, TypeVar, cast

import torch
from ncps.torch import LTC
from torch import Tensor, nn


class _Structure(NamedTuple):
    """Index form of the wiring masks (constants, no gradient)."""

    flat: torch.Tensor  # [K] flat indices src * S + dst of the recurrent synapses
    src_onehot: torch.Tensor  # [S, K] one-hot of each synapse's source neuron
    dst_onehot: torch.Tensor  # [K, S] one-hot of each synapse's target neuron
    s_flat: torch.Tensor  # [Ks] flat indices src * S + dst of the sensory synapses
    s_src: torch.Tensor  # [Ks] sensory source feature of each sensory synapse
    s_src_onehot: torch.Tensor  # [F, Ks]
    s_dst_onehot: torch.Tensor  # [Ks, S]


def _structure(mask: torch.Tensor, sensory_mask: torch.Tensor) -> _Structure:
    s = mask.shape[1]
    src, dst = mask.nonzero(as_tuple=True)
    s_src, s_dst = sensory_mask.nonzero(as_tuple=True)
    ks = s_src.numel()
    s_src_onehot = torch.zeros(sensory_mask.shape[0], ks, dtype=mask.dtype, device=mask.device)
    s_src_onehot[s_src, torch.arange(ks, device=mask.device)] = 1.0
    dtype, device = mask.dtype, mask.device
    k = src.numel()
    src_onehot = torch.zeros(s, k, dtype=dtype, device=device)
    src_onehot[src, torch.arange(k, device=device)] = 1.0
    return _Structure(
        flat=src * s + dst,
        src_onehot=src_onehot,
        dst_onehot=nn.functional.one_hot(dst, s).to(dtype),
        s_flat=s_src * s + s_dst,
        s_src=s_src,
        s_src_onehot=s_src_onehot,
        s_dst_onehot=nn.functional.one_hot(s_dst, s).to(dtype),
    )


class _Prepared(NamedTuple):
    """Everything the unfold loop needs that does not depend on the state (built once per forward)."""

    gate: torch.Tensor  # G [S, K]
    bias: torch.Tensor  # b [K]
    syn: torch.Tensor  # [K, 2S]: each synapse's w * erev and w into its target's num / den column
    cm_t: torch.Tensor  # [S]: cm / (elapsed time / unfolds)
    const: torch.Tensor  # [2S]: gleak * vleak (numerators), gleak + epsilon (denominators)
    s_src: torch.Tensor  # [Ks]
    s_mu: torch.Tensor  # [Ks]
    s_sigma: torch.Tensor  # [Ks]
    s_weights: torch.Tensor  # [Ks, 2S]: positive sensory w (masked) times [erev | 1] into the targets


def _solve(
    v0: Tensor, drive: Tensor, weights: Tensor, gate: Tensor, bias: Tensor, unfolds: int
) -> tuple[Tensor, Tensor]:
    """The ODE solver over ``T`` steps of ``unfolds`` unfolds, keeping what the backward needs.

    ``drive`` [T, B, 2S] holds each step's numerator and denominator terms that do not depend on the
    state. Returns ``(sv, nd)``: ``sv`` [N + 1, B, K + S] the synapse activations and the state entering
    each of the N = T * unfolds unfolds (the state after the last one in ``sv[N, :, K:]``) and ``nd``
    [N, B, 2S] their numerators and denominators.
    """
    return _pair_as_one(_solve_pair(v0, drive[:, None], weights[None], gate[None], bias[None], unfolds))


def _pair_as_one(pair: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_solve_pair`'s result for a pair of one network, as :func:`_solve`'s."""
    sv, nd = pair
    return sv[:, 0], nd[:, 0]


def _solve_pair(
    v0: torch.Tensor,
    drive: torch.Tensor,
    weights: torch.Tensor,
    gate: torch.Tensor,
    bias: torch.Tensor,
    unfolds: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_solve` for two networks of the same wiring at once (the learner's online and target
    networks on one batch), both from ``v0`` [B, S]: ``drive`` [T, 2, B, 2S] (the state-free terms,
    ``cm_t`` included), ``weights`` [2, K + S, 2S], ``gate`` [2, S, K], ``bias`` [2, 1, K]. Returns ``sv``
    [N + 1, 2, B, K + S] and ``nd`` [N, 2, B, 2S]: each unfold is four batched operations for both."""
    t_len, two, b, s2 = drive.shape
    s = s2 // 2
    k = gate.shape[2]
    n = t_len * unfolds
    sv = torch.empty([n + 1, two, b, k + s], dtype=drive.dtype, device=drive.device)
    nd = torch.empty([n, two, b, s2], dtype=drive.dtype, device=drive.device)
    sv[0, :, :, k:] = v0
    # Views made in a few calls up front rather than by slicing in the loop.
    rows = sv.unbind(0)
    acts = sv[:, :, :, :k].unbind(0)
    states = sv[:, :, :, k:].unbind(0)
    nds = nd.unbind(0)
    nums = nd[:, :, :, :s].unbind(0)
    dens = nd[:, :, :, s:].unbind(0)
    drives = drive.unbind(0)
    i = 0
    for t in range(t_len):
        c = drives[t]
        for _ in range(unfolds):
            torch.sigmoid(torch.baddbmm(bias, states[i], gate), out=acts[i])
            torch.baddbmm(c, rows[i], weights, out=nds[i])
            torch.div(nums[i], dens[i], out=states[i + 1])
            i += 1
    return sv, nd


def _solve_backward(
    sv: Tensor, nd: Tensor, weights: Tensor, gate: Tensor, grad_states: Tensor, unfolds: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Back through :func:`_solve`: ``(dL/dv0, gnd, gz)`` with ``gnd`` [N, B, 2S] the gradients of every
    unfold's ``[numerator, -denominator]`` and ``gz`` [N, B, K] those of its synapse pre-activations.

    Four operations per unfold: with ``v' = num / den``, ``[g_num, g_den] = g * [1 / den, v' / den]``
    is one product with factors computed for all unfolds at once."""
    n1, b, ks = sv.shape
    n = n1 - 1
    s = nd.shape[2] // 2
    k = ks - s
    t_len = n // unfolds
    act = sv[:n, :, :k]
    dsig = act - act * act  # sigmoid'(z) = s (1 - s), all unfolds at once
    inv = torch.reciprocal(nd[:, :, s:])
    factors = torch.stack([inv, inv * sv[1:, :, k:]], dim=2)  # [N, B, 2, S]: 1 / den, v' / den
    # dL/d[s, v] = [g_num, g_den] @ W^T with g_den = -g_num * v': keep +g_num * v' and flip the sign
    # of W's denominator half instead.
    signed_t = torch.cat([weights[:, :s], -weights[:, s:]], dim=1).t().contiguous()  # [2S, K + S]
    gate_t = gate.t().contiguous()  # [K, S]
    gnd = torch.empty([n, b, 2 * s], dtype=sv.dtype, device=sv.device)
    gz = torch.empty([n, b, k], dtype=sv.dtype, device=sv.device)
    gnds = gnd.unbind(0)
    gnd_pairs = gnd.view(n, b, 2, s).unbind(0)
    gzs = gz.unbind(0)
    dsigs = dsig.unbind(0)
    scales = factors.unbind(0)
    grads = grad_states.unbind(0)
    g = torch.zeros([b, s], dtype=sv.dtype, device=sv.device)
    i = n - 1
    for t in range(t_len - 1, -1, -1):
        g = g + grads[t]
        for _ in range(unfolds):
            torch.mul(g.unsqueeze(1), scales[i], out=gnd_pairs[i])
            gsv = torch.mm(gnds[i], signed_t)  # [B, K + S]
            torch.mul(gsv[:, :k], dsigs[i], out=gzs[i])
            g = torch.addmm(gsv[:, k:], gzs[i], gate_t)
            i -= 1
    return g, gnd, gz


def _infer(
    x: torch.Tensor,
    v0: torch.Tensor,
    s_gate: torch.Tensor,
    s_bias: torch.Tensor,
    s_weights: torch.Tensor,
    const: torch.Tensor,
    weights: torch.Tensor,
    gate: torch.Tensor,
    bias: torch.Tensor,
    out_w: torch.Tensor,
    out_b: torch.Tensor,
    unfolds: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The whole forward without gradients, for ``x`` [B, T, F]: ``(readout [B, T, motor], h [B, S])``.

    The input mapping is folded into the sensory synapses (``s_gate`` [F, Ks], ``s_bias`` [Ks]: their
    pre-activations are ``x @ s_gate + s_bias``), and two rotating buffers replace :func:`_solve`'s
    record of every unfold.
    """
    b, t_len, f = x.shape
    s = v0.shape[1]
    k = gate.shape[1]
    act = torch.addmm(s_bias, x.reshape(b * t_len, f), s_gate).sigmoid_()
    drive = torch.addmm(const, act, s_weights).view(b, t_len, 2 * s)
    buf = torch.empty([2, b, k + s], dtype=x.dtype, device=x.device)
    nd = torch.empty([b, 2 * s], dtype=x.dtype, device=x.device)
    out = torch.empty([b, t_len, s], dtype=x.dtype, device=x.device)
    rows = buf.unbind(0)
    acts = buf[:, :, :k].unbind(0)
    vs = buf[:, :, k:].unbind(0)
    num = nd[:, :s]
    den = nd[:, s:]
    vs[0].copy_(v0)
    j = 0
    for t in range(t_len):
        c = drive[:, t]
        for _ in range(unfolds):
            torch.sigmoid(torch.addmm(bias, vs[j], gate), out=acts[j])
            torch.addmm(c, rows[j], weights, out=nd)
            j = 1 - j
            torch.div(num, den, out=vs[j])
        out[:, t] = vs[j]
    return torch.addcmul(out_b, out[:, :, : out_w.shape[0]], out_w), out[:, t_len - 1]


class _InferConsts(NamedTuple):
    """:func:`_infer`'s constants (cached between weight changes)."""

    s_gate: torch.Tensor
    s_bias: torch.Tensor
    s_weights: torch.Tensor
    const: torch.Tensor
    weights: torch.Tensor
    gate: torch.Tensor
    bias: torch.Tensor
    out_w: torch.Tensor
    out_b: torch.Tensor


def _with_leak(
    syn: torch.Tensor, cm_t: torch.Tensor, const: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The solver's W [K + S, 2S] (``cm_t`` on the numerator diagonal under the synapses) and its
    constant terms with ``cm_t`` added to the denominators."""
    diag = torch.diag(cm_t)
    weights = torch.cat([syn, torch.cat([diag, torch.zeros_like(diag)], dim=1)], dim=0)
    return weights, const + torch.cat([torch.zeros_like(cm_t), cm_t])


_Loop = TypeVar("_Loop", bound=Callable[..., Any])
_SCRIPTED: dict[Callable[..., Any], Callable[..., Any]] = {}


def _scripted(plain: _Loop) -> _Loop:
    """The TorchScript version of ``plain``, one of the loops above, with its signature (compiled on
    first use; plain Python when TorchScript is unavailable or disabled with ``PYTORCH_JIT=0``)."""
    fn = _SCRIPTED.get(plain)
    if fn is None:
        try:
            with warnings.catch_warnings():  # torch >= 2.10 marks TorchScript deprecated
                warnings.simplefilter("ignore", DeprecationWarning)
                fn = torch.jit.script(plain)
        except Exception:  # pragma: no cover - a torch build without TorchScript
            fn = plain
        _SCRIPTED[plain] = fn
    return cast(_Loop, fn)


class _LTCUnfold(torch.autograd.Function):
    """The ODE solver over a whole sequence with a hand-written backward.

    Inputs: ``v0`` [B, S], ``drive`` [T, B, 2S] (the state-free terms, without ``cm_t``), ``syn``
    [K, 2S], ``cm_t`` [S], ``gate`` G [S, K], ``bias`` [K]; output: the states after each step
    [T, B, S].

    ``cm_t`` enters the numerator as ``cm_t * v`` and the denominator as ``cm_t``; its gradient is
    summed as ``g_num * (v_in - v_out)`` per unfold, not as the two large, nearly cancelling sums
    ``g_num * v_in`` and ``g_den`` apart (float32 would lose digits to the cancellation).
    """

    @staticmethod
    def forward(
        ctx: Any,
        v0: Tensor,
        drive: Tensor,
        syn: Tensor,
        cm_t: Tensor,
        gate: Tensor,
        bias: Tensor,
        unfolds: int,
    ) -> Tensor:
        weights, const = _with_leak(syn, cm_t, torch.zeros_like(drive[0, 0]))
        sv, nd = _scripted(_solve)(v0, drive + const, weights, gate, bias, unfolds)
        ctx.save_for_backward(sv, nd, weights, gate)
        ctx.unfolds = unfolds
        k = gate.shape[1]
        return sv[unfolds::unfolds, :, k:].clone()

    @staticmethod
    def backward(ctx: Any, grad_states: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        sv, nd, weights, gate = ctx.saved_tensors
        return (*_unfold_grads(sv, nd, weights, gate, grad_states, ctx.unfolds, ctx.needs_input_grad), None)


def _unfold_grads(
    sv: torch.Tensor,
    nd: torch.Tensor,
    weights: torch.Tensor,
    gate: torch.Tensor,
    grad_states: torch.Tensor,
    unfolds: int,
    needs: tuple[bool, ...],
) -> tuple[torch.Tensor | None, ...]:
    """The gradients of ``(v0, drive, syn, cm_t, gate, bias)`` (None where ``needs`` is False) from the
    solver's record ``sv``, ``nd`` and the gradients of the states after each step."""
    g, gnd, gz = _scripted(_solve_backward)(sv, nd, weights, gate, grad_states.contiguous(), unfolds)
    n1, b, ks = sv.shape
    n, s = n1 - 1, nd.shape[2] // 2
    k = ks - s
    need_v0, need_drive, need_syn, need_cm, need_gate, need_bias = needs[:6]
    g_drive = g_syn = g_cm = g_gate = g_bias = None
    if need_drive:
        g_drive = gnd.view(n // unfolds, unfolds, b, 2 * s).sum(dim=1)
        g_drive[..., s:].neg_()
    if need_syn:
        g_syn = sv[:n, :, :k].reshape(n * b, k).t() @ gnd.view(n * b, 2 * s)
        g_syn[:, s:].neg_()
    if need_cm:
        states = sv[:, :, k:]
        g_cm = (gnd[:, :, :s] * (states[:n] - states[1:])).sum(dim=(0, 1))
    if need_gate:
        g_gate = _states_in(sv, n, k).t() @ gz.view(n * b, k)
    if need_bias:
        g_bias = gz.sum(dim=(0, 1))
    return (g if need_v0 else None), g_drive, g_syn, g_cm, g_gate, g_bias


class _LTCUnfoldPair(torch.autograd.Function):
    """:class:`_LTCUnfold` of the online network (recorded for its backward) and, in the same loop, the
    target network's forward on the same initial state (no gradient). Extra inputs: the target's
    ``drive`` [T, B, 2S] (``cm_t`` included), solver ``weights`` [K + S, 2S], ``gate`` and ``bias``;
    outputs: the states after each step [T, B, S] of each."""

    @staticmethod
    def forward(
        ctx: Any,
        v0: Tensor,
        online_drive: Tensor,
        online_syn: Tensor,
        online_cm_t: Tensor,
        online_gate: Tensor,
        online_bias: Tensor,
        target_drive: Tensor,
        target_weights: Tensor,
        target_gate: Tensor,
        target_bias: Tensor,
        unfolds: int,
    ) -> tuple[Tensor, Tensor]:
        weights, const = _with_leak(online_syn, online_cm_t, torch.zeros_like(online_drive[0, 0]))
        sv, nd = _scripted(_solve_pair)(
            v0,
            torch.stack([online_drive + const, target_drive], dim=1),
            torch.stack([weights, target_weights]),
            torch.stack([online_gate, target_gate]),
            torch.stack([online_bias, target_bias]).unsqueeze(1),
            unfolds,
        )
        k = online_gate.shape[1]
        ctx.save_for_backward(sv[:, 0], nd[:, 0], weights, online_gate)
        ctx.unfolds = unfolds
        steps = sv[unfolds::unfolds, :, :, k:]
        target_states = steps[:, 1].clone()
        ctx.mark_non_differentiable(target_states)
        return steps[:, 0].clone(), target_states

    @staticmethod
    def backward(
        ctx: Any, grad_states: torch.Tensor, _target: torch.Tensor
    ) -> tuple[torch.Tensor | None, ...]:
        sv, nd, weights, gate = ctx.saved_tensors
        grads = _unfold_grads(sv, nd, weights, gate, grad_states, ctx.unfolds, ctx.needs_input_grad)
        return (*grads, None, None, None, None, None)


def _states_in(sv: torch.Tensor, n: int, k: int) -> torch.Tensor:
    """The states entering the N unfolds as one [N * B, S] matrix."""
    return sv[:n, :, k:].reshape(n * sv.shape[1], sv.shape[2] - k)


class FastLTC(LTC):  # type: ignore[misc]  # ncps ships no type information: its LTC is Any
    """``ncps.torch.LTC`` with a fused solver; same constructor, parameters and ``state_dict``.

    ``forward(input, hx=None, timespans=None) -> (readout, hx)`` exactly as ncps's (batch-first or
    not, batched or not, ``return_sequences``); with ``timespans`` or ``mixed_memory`` it is ncps's
    own forward.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._structure_key: tuple[object, ...] | None = None
        self._structure_cache: _Structure | None = None
        self._prepared_key: tuple[tuple[int, int], ...] | None = None
        self._prepared: _InferConsts | None = None

    # -- preparation ------------------------------------------------------------------------------

    def _get_structure(self) -> _Structure:
        cell = self.rnn_cell
        mask, smask = cell.sparsity_mask, cell.sensory_sparsity_mask
        key = (
            mask.data_ptr(),
            mask._version,
            smask.data_ptr(),
            smask._version,
            mask.dtype,
            mask.device,
        )
        if key != self._structure_key or self._structure_cache is None:
            with torch.inference_mode(False), torch.no_grad():  # kept: never an inference tensor
                self._structure_cache = _structure(mask.detach(), smask.detach())
            self._structure_key = key
        return self._structure_cache

    def _cell_params(self) -> list[nn.Parameter]:
        return list(self.rnn_cell._parameters.values())

    def _infer_consts(self, params: list[nn.Parameter]) -> _InferConsts:
        """:func:`_infer`'s constants, reused while no parameter has changed (an actor between weight
        updates): an in-place update or a reload bumps a version (or moves the data) and rebuilds them."""
        key = tuple((p.data_ptr(), p._version) for p in params)
        if key != self._prepared_key or self._prepared is None:
            cell = self.rnn_cell
            # kept past this call, as above; inference_mode(False) enables grad mode, so no_grad goes inside
            with torch.inference_mode(False), torch.no_grad():
                p = self._build_prepared()
                weights, const = _with_leak(p.syn, p.cm_t, p.const)
                in_w = cell.input_w if cell._input_mapping in ("affine", "linear") else None
                in_b = cell.input_b if cell._input_mapping == "affine" else None
                scale = p.s_sigma if in_w is None else in_w[p.s_src] * p.s_sigma
                shift = -p.s_mu if in_b is None else in_b[p.s_src] - p.s_mu
                motor = cell.motor_size
                out_w = cell.output_w if cell._output_mapping in ("affine", "linear") else None
                out_b = cell.output_b if cell._output_mapping == "affine" else None
                self._prepared = _InferConsts(
                    s_gate=self._get_structure().s_src_onehot * scale,
                    s_bias=shift * p.s_sigma,
                    s_weights=p.s_weights,
                    const=const,
                    weights=weights,
                    gate=p.gate,
                    bias=p.bias,
                    out_w=torch.ones(motor, dtype=const.dtype, device=const.device)
                    if out_w is None
                    else out_w,
                    out_b=torch.zeros(motor, dtype=const.dtype, device=const.device)
                    if out_b is None
                    else out_b,
                )
            self._prepared_key = key
        return self._prepared

    def _build_prepared(self) -> _Prepared:
        cell = self.rnn_cell
        st = self._get_structure()
        pos = cell.make_positive_fn
        # One gather per synapse group: [sigma, mu, w, erev] of the synapses that exist.
        sigma, mu, w, erev = (
            torch.stack([cell.sigma, cell.mu, cell.w, cell.erev]).reshape(4, -1).index_select(1, st.flat)
        )
        mask = cell.sparsity_mask.detach().reshape(-1).index_select(0, st.flat)
        w = pos(w) * mask
        cm_t = pos(cell.cm) / (1.0 / cell._ode_unfolds)  # as ncps: cm / (elapsed_time / unfolds)
        gleak = pos(cell.gleak)
        syn = torch.cat([st.dst_onehot * (w * erev).unsqueeze(1), st.dst_onehot * w.unsqueeze(1)], dim=1)
        s_sigma, s_mu, s_w, s_erev = (
            torch.stack([cell.sensory_sigma, cell.sensory_mu, cell.sensory_w, cell.sensory_erev])
            .reshape(4, -1)
            .index_select(1, st.s_flat)
        )
        s_mask = cell.sensory_sparsity_mask.detach().reshape(-1).index_select(0, st.s_flat)
        s_w = pos(s_w) * s_mask
        s_weights = torch.cat(
            [st.s_dst_onehot * (s_w * s_erev).unsqueeze(1), st.s_dst_onehot * s_w.unsqueeze(1)], dim=1
        )
        return _Prepared(
            gate=st.src_onehot * sigma,
            bias=-(sigma * mu),
            syn=syn,
            cm_t=cm_t,
            const=torch.cat([gleak * cell.vleak, gleak + cell._epsilon]),
            s_src=st.s_src,
            s_mu=s_mu,
            s_sigma=s_sigma,
            s_weights=s_weights,
        )

    # -- forward ----------------------------------------------------------------------------------

    def forward(
        self, input: torch.Tensor, hx: torch.Tensor | None = None, timespans: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if timespans is not None or self.use_mixed:
            delegated: tuple[torch.Tensor, torch.Tensor] = super().forward(input, hx, timespans)
            return delegated
        cell = self.rnn_cell
        is_batched = input.dim() == 3
        if not is_batched:
            input = input.unsqueeze(0)
            if hx is not None:
                if hx.dim() != 1:
                    raise RuntimeError(
                        f"For unbatched 1-D input, hx should also be 1-D but got ({hx.dim()}-D) tensor"
                    )
                hx = hx.unsqueeze(0)
        elif hx is not None and hx.dim() != 2:
            raise RuntimeError(f"For batched 2-D input, hx should also be 2-D but got ({hx.dim()}-D) tensor")
        x = input if (self.batch_first or not is_batched) else input.transpose(0, 1)  # [B, T, F]
        if hx is None:
            hx = torch.zeros(x.shape[0], cell.state_size, dtype=x.dtype, device=x.device)
        params = self._cell_params()
        need_grad = torch.is_grad_enabled() and (
            x.requires_grad or hx.requires_grad or any(p.requires_grad for p in params)
        )
        if need_grad:
            readout, h_last = self._forward_train(x, hx)
        else:
            readout, h_last = _scripted(_infer)(x, hx, *self._infer_consts(params), cell._ode_unfolds)
        if not self.return_sequences:
            readout = readout[:, -1]
        elif not self.batch_first and is_batched:
            readout = readout.transpose(0, 1)
        if not is_batched:
            readout = readout.squeeze(0)
            h_last = h_last[0]
        return readout, h_last

    def _forward_train(self, x: torch.Tensor, hx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The forward recorded for autograd, ``x`` [B, T, F] -> (readout [B, T, motor], h [B, S])."""
        p = self._build_prepared()
        drive = self._drive(x, p)
        # torch's autograd.Function.apply is untyped
        states: torch.Tensor = _LTCUnfold.apply(  # type: ignore[no-untyped-call]
            hx, drive, p.syn, p.cm_t, p.gate, p.bias, self.rnn_cell._ode_unfolds
        )
        return self._map_outputs(states).transpose(0, 1), states[-1]

    def _drive(self, x: torch.Tensor, p: _Prepared) -> torch.Tensor:
        """The sensory synapses of all T steps at once, ``x`` [B, T, F] -> their numerator/denominator
        terms [T, B, 2S] (``p.const`` included, ``cm_t`` not)."""
        cell = self.rnn_cell
        b, t_len, f = x.shape
        xt = x.transpose(0, 1).reshape(t_len * b, f)
        if cell._input_mapping in ("affine", "linear"):
            xt = xt * cell.input_w
        if cell._input_mapping == "affine":
            xt = xt + cell.input_b
        act = torch.sigmoid((xt.index_select(1, p.s_src) - p.s_mu) * p.s_sigma)
        return torch.addmm(p.const, act, p.s_weights).view(t_len, b, 2 * cell.state_size)

    def pairs_with(self, target: nn.Module) -> bool:
        """Whether :meth:`forward_pair` can run this (online) and ``target`` in one loop: both fast LTCs
        of the same wiring and solver, batch-first, returning sequences, without mixed memory."""
        if not isinstance(target, FastLTC) or self.use_mixed or target.use_mixed:
            return False
        a, b = self.rnn_cell, target.rnn_cell
        return (
            self.batch_first
            and target.batch_first
            and self.return_sequences
            and target.return_sequences
            and a._ode_unfolds == b._ode_unfolds
            and a.state_size == b.state_size
            and a.motor_size == b.motor_size
            and torch.equal(a.sparsity_mask, b.sparsity_mask)
            and torch.equal(a.sensory_sparsity_mask, b.sensory_sparsity_mask)
        )

    def forward_pair(
        self, target: FastLTC, x: torch.Tensor, x_target: torch.Tensor, hx: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """This network's readout on ``x`` [B, T, F] (recorded for autograd) and ``target``'s on
        ``x_target`` (no gradient), both from ``hx`` [B, S], in one solver loop (:meth:`pairs_with`);
        returns the two readouts [B, T, motor]."""
        p = self._build_prepared()
        drive = self._drive(x, p)
        with torch.no_grad():  # the target's constants are cached while its weights do not change
            c = target._infer_consts(target._cell_params())
            b, t_len, f = x_target.shape
            xt = x_target.transpose(0, 1).reshape(t_len * b, f)
            act = torch.addmm(c.s_bias, xt, c.s_gate).sigmoid_()
            t_drive = torch.addmm(c.const, act, c.s_weights).view(t_len, b, -1)
        # torch's autograd.Function.apply is untyped
        states, t_states = _LTCUnfoldPair.apply(  # type: ignore[no-untyped-call]
            hx,
            drive,
            p.syn,
            p.cm_t,
            p.gate,
            p.bias,
            t_drive,
            c.weights,
            c.gate,
            c.bias,
            self.rnn_cell._ode_unfolds,
        )
        with torch.no_grad():
            t_readout = target._map_outputs(t_states).transpose(0, 1)
        return self._map_outputs(states).transpose(0, 1), t_readout

    def _map_outputs(self, states: torch.Tensor) -> torch.Tensor:
        cell = self.rnn_cell
        out = states[..., : cell.motor_size] if cell.motor_size < cell.state_size else states
        if cell._output_mapping in ("affine", "linear"):
            out = out * cell.output_w
        if cell._output_mapping == "affine":
            out = out + cell.output_b
        return out
