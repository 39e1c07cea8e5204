"""``ncpdoom bench ltc``: the fast LTC layer against ncps's, on inference and training batches, with
the largest output difference between them."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any

from common.config import Config, ModelConfig
from services.bench.shared import Result, format_table, interleave, sizes

ROW = ("case", "batch", "seq_len", "ncps_ms", "fast_ms", "ratio", "cpu_ratio", "max_abs_diff")


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """Both LTC implementations in alternating rounds, inference batch sizes and training sequences."""
    round_s, rounds = sizes(args, 0.4, 7, 0.02, 1)
    result = ltc_benchmark(
        cfg,
        inference_batches=(1, 16) if args.quick else (1, 2, 4, 8, 16),
        train_batch=4 if args.quick else 32,
        seq_lens=[3] if args.quick else [cfg.replay.seq_len + 1, 16],
        rounds=rounds,
        round_s=round_s,
    )
    return result, ltc_table(result)


def ltc_pair(
    model_cfg: ModelConfig, in_features: int = 80, seed: int = 0, scale: float = 0.1, **kwargs: Any
) -> tuple[Any, Any]:
    """ncps's LTC and the fast LTC with identical weights, both perturbed off the initialisation by the
    same ``scale`` x N(0, 1) draw (0: ncps's initial values). ``kwargs`` go to both constructors
    (default: batch first, the config's ODE unfolds)."""
    import torch
    from ncps.torch import LTC

    from common.agent.ltc import FastLTC
    from common.agent.models import make_wiring

    kwargs = {"batch_first": True, "ode_unfolds": model_cfg.ode_unfolds, **kwargs}
    ref = LTC(in_features, make_wiring(model_cfg), **kwargs)
    fast = FastLTC(in_features, make_wiring(model_cfg), **kwargs)
    fast.load_state_dict(ref.state_dict())
    if scale:
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for a, b in zip(ref.parameters(), fast.parameters(), strict=True):
                if a.requires_grad:
                    d = scale * torch.randn(a.shape, generator=g)
                    a += d
                    b += d
    return ref, fast


def _ltc_outputs(module: Any, x: Any, h: Any, train: bool) -> list[Any]:
    import torch

    module.zero_grad(set_to_none=True)
    xi = x.clone().requires_grad_(train)
    with torch.set_grad_enabled(train):
        y, hn = module(xi, h)
    out = [y.detach(), hn.detach()]
    if train:
        (y.square().mean() + hn.mean()).backward()
        out += [p.grad for p in module.parameters() if p.requires_grad] + [xi.grad]
    return out


def ltc_benchmark(
    cfg: Config,
    inference_batches: Sequence[int] = (1, 2, 4, 8, 16),
    train_batch: int = 32,
    seq_lens: Sequence[int] | None = None,
    rounds: int = 5,
    round_s: float = 0.3,
) -> dict[str, Any]:
    """ncps's LTC against the fast LTC: one-step inference at each batch size (no gradients), and a
    training batch of ``train_batch`` sequences of each length, forward (recording the graph) and
    forward+backward. Each case also checks the two agree (max abs difference of outputs, final
    state and, for training, every parameter's and the input's gradient)."""
    import torch

    ref, fast = ltc_pair(cfg.model)
    s = ref.state_size
    seq_lens = list(seq_lens) if seq_lens else [cfg.replay.seq_len + 1]
    g = torch.Generator().manual_seed(1)
    cases: list[tuple[str, int, int]] = [("inference", b, 1) for b in inference_batches]
    for t in seq_lens:
        cases += [("train forward", train_batch, t), ("train forward+backward", train_batch, t)]
    rows: list[dict[str, Any]] = []
    for kind, b, t in cases:
        x = torch.rand(b, t, ref.sensory_size, generator=g)
        h = torch.rand(b, s, generator=g) * 2 - 1
        train = kind != "inference"
        check = [_ltc_outputs(m, x, h, train) for m in (ref, fast)]
        diff = max(float((a - c).abs().max()) for a, c in zip(*check, strict=True) if a.numel())

        def side(module: Any, kind: str = kind, x: Any = x, h: Any = h) -> Callable[[], Any]:
            if kind == "inference":

                def fn() -> Any:
                    with torch.no_grad():
                        return module(x, h)

            elif kind == "train forward":

                def fn() -> Any:
                    return module(x.requires_grad_(True), h)

            else:

                def fn() -> Any:
                    y, _ = module(x.requires_grad_(True), h)
                    y.sum().backward()

            return fn

        timing = interleave({"ncps": side(ref), "fast": side(fast)}, rounds=rounds, round_s=round_s)
        rows.append(
            {
                "case": kind,
                "batch": b,
                "seq_len": t,
                "ncps_ms": 1e3 * timing["ncps"].wall_s,
                "fast_ms": 1e3 * timing["fast"].wall_s,
                "ratio": timing["ncps"].wall_s / timing["fast"].wall_s,
                "cpu_ratio": timing["ncps"].cpu_s / timing["fast"].cpu_s,
                "max_abs_diff": diff,
            }
        )
    return {
        "name": "ltc",
        "cases": rows,
        "ratio": min(r["ratio"] for r in rows),
        "max_abs_diff": max(r["max_abs_diff"] for r in rows),
        "goal": {"ratio_at_least": 3.0, "max_abs_diff_at_most": 1e-5},
    }


def ltc_table(result: dict[str, Any]) -> str:
    header = ("case", "batch", "T", "ncps ms", "fast ms", "speed-up", "cpu speed-up", "max |diff|")
    return format_table(header, [tuple(r[k] for k in ROW) for r in result["cases"]])
