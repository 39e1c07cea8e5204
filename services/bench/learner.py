"""``ncpdoom bench learner``: the learner's update against the code before the fused pass and against
the floor its arithmetic sets; or (``--device``) the update on a GPU against the same on the CPU.

For each of ``--models`` (default ncp and gru), taking turns in one run
(:func:`services.bench.shared.interleave`):

* **update**: ``LearnerCore.train_once`` of this tree (replay sampling, the double-DQN update with both
  networks' forward in one pass, the backward, Adam, the priority write-back) plus a weights encoding
  every ``publish_every`` updates, as the learner service runs it; no Zenoh.
* **baseline**: the same in the tree of ``--baseline REV`` (default: the last commit before the fused
  pass), read with ``git archive`` into a temporary folder and run in a child process with its own
  imports; each call is one update there (a pipe round trip included).
* **gemm**: a 512 x 512 float32 matrix product on one thread: this machine's arithmetic rate, now.

The update's FLOPs are counted from the model itself (``torch.utils.flop_counter`` over the plain
layers' online forward, target forward and backward on a batch), and the **floor** is those FLOPs at
the GEMM rate: what one update would cost if it ran at the speed of a large matrix product.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from common.config import Config, ModelConfig
from common.wire import codec
from services.bench.shared import (
    Result,
    baseline_tree,
    format_table,
    interleave,
    progress,
    sizes,
    synthetic_sequences,
    with_fields,
)

BASELINE = (
    "5b2ee23"  # the last commit before the fused update (common/agent/cnn_pair.py, the paired LTC loop)
)
GEMM_SIDE = 512

# The baseline's side, run by the baseline tree's own Python modules: the learner core filled with the
# same synthetic experience, one update per line read. Each name is looked up at its home in this layout of
# the tree and in the earlier ones, so any revision since the learner core can be the baseline.
_DRIVER = r"""
import importlib, json, sys, tempfile
from pathlib import Path
import common
from common.config import Config, ModelConfig

def first(*names):  # the first of these module:attribute names that the tree has
    for name in names:
        module, _, attribute = name.partition(":")
        try:
            return getattr(importlib.import_module(module), attribute)
        except (ImportError, AttributeError):
            pass
    raise ImportError(f"the baseline tree has none of {names}")

LearnerCore = first("common.learning.learner:LearnerCore", "common.learner_core:LearnerCore")
encode_experience = first("common.wire.codec:encode_experience", "common.wire:encode_experience")
synthetic_sequences = first(
    "services.bench.shared:synthetic_sequences",
    "services.bench.measures:synthetic_sequences",
    "common.benchmarks:synthetic_sequences",
)
data = json.loads(Path(sys.argv[1]).read_text())
sections = {name: field.annotation.model_fields for name, field in Config.model_fields.items()}
cfg = Config.model_validate(  # the fields this tree knows (a later tree may have added some)
    {s: {k: v for k, v in f.items() if k in sections[s]} for s, f in data.items() if s in sections}
)
core = LearnerCore(cfg, Path(tempfile.mkdtemp(prefix="ncpdoom-baseline-")))
rc, per_msg = cfg.replay, cfg.actor.send_sequences
seqs = synthetic_sequences(
    max(rc.min_size, 4 * cfg.learn.batch_size), rc.seq_len, cfg.env.frame_size, core.learner.online.state_size
)
for i in range(0, len(seqs), per_msg):
    core.ingest([encode_experience(f"baseline-{i}", seqs[i : i + per_msg], cfg.env.scenario)])
print("ready", Path(common.__file__).resolve().parent, flush=True)
for line in sys.stdin:
    core.train_once()
    if core.learner.updates % cfg.learn.publish_every == 0:
        core.encode_weights()
    print("ok", flush=True)
"""


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """Per model: this tree's update, the baseline tree's, the GEMM rate; FLOPs, floor and ratios.
    With ``--device``: :func:`bench_devices` instead."""
    if args.device:
        return bench_devices(args, cfg)
    round_s, rounds = sizes(args, 3.0, 5, 0.05, 1)
    if args.quick:
        cfg = with_fields(cfg, learn={"batch_size": 2}, replay={"min_size": 4, "capacity": 64, "seq_len": 4})
    rev = args.baseline if args.baseline is not None else (None if args.quick else BASELINE)
    rev = None if rev in ("", "none") else rev
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    lc, rc = cfg.learn, cfg.replay
    results: dict[str, Any] = {}
    rows = []
    with contextlib.ExitStack() as stack:
        tree = stack.enter_context(baseline_tree(rev)) if rev else None
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ncpdoom-bench-")))
        gemm, gemm_flops = gemm_side(GEMM_SIDE if not args.quick else 64)
        for model in progress(models, "bench learner", "model"):
            mcfg = with_fields(cfg, model={"name": model}, learn={"device": "cpu"})
            core = filled_core(mcfg, tmp / model)
            sides: dict[str, Callable[[], Any]] = {"update": update_step(core), "gemm": gemm}
            child = stack.enter_context(baseline_child(tree, mcfg, tmp / f"{model}.json")) if tree else None
            if child is not None:
                sides["baseline"] = child
            timing = interleave(sides, rounds=rounds, round_s=round_s, warmup=2)
            flops = update_flops(core)
            gemm_rate = gemm_flops / timing["gemm"].wall_s
            update_s = timing["update"].wall_s
            floor_s = flops / gemm_rate
            entry: dict[str, Any] = {
                "ms_per_update": 1e3 * update_s,
                "cpu_ms_per_update": 1e3 * timing["update"].cpu_s,
                "updates_per_s": 1.0 / update_s,
                "gflop_per_update": flops / 1e9,
                "gemm_gflops": gemm_rate / 1e9,
                "floor_ms": 1e3 * floor_s,
                "x_floor": update_s / floor_s,
                "floor_fraction": floor_s / update_s,
            }
            if child is not None:
                base_s = timing["baseline"].wall_s
                entry.update(baseline_ms_per_update=1e3 * base_s, speedup=base_s / update_s)
            results[model] = entry
            rows.append(
                (
                    model,
                    entry["ms_per_update"],
                    entry.get("baseline_ms_per_update"),
                    entry.get("speedup"),
                    entry["gflop_per_update"],
                    entry["gemm_gflops"],
                    entry["floor_ms"],
                    entry["x_floor"],
                )
            )
    speedups = [e["speedup"] for e in results.values() if "speedup" in e]
    result: dict[str, Any] = {
        "name": "learner",
        "batch_size": lc.batch_size,
        "seq_len": rc.seq_len,
        "baseline": rev,
        "models": results,
        "ratio": min(speedups) if speedups else None,
    }
    header = ("model", "ms/update", "baseline ms", "speed-up", "GFLOP", "GEMM GFLOP/s", "floor ms", "x floor")
    table = format_table(header, rows)
    table += (
        f"\nbatch {lc.batch_size} x {rc.seq_len} steps, one thread; baseline: "
        f"{rev or 'none'}; floor: the update's FLOPs at the rate of a {GEMM_SIDE}x{GEMM_SIDE} matmul "
        "measured in the same run; ratio: the smallest speed-up over the baseline"
    )
    return result, table


def filled_core(cfg: Config, run_dir: Path) -> Any:
    """A ``LearnerCore`` with replay filled by synthetic experience (the networks' cost does not depend
    on the pixels), at least four batches of it."""
    from common.learning.learner import LearnerCore

    core = LearnerCore(cfg, run_dir)
    rc, per_msg = cfg.replay, cfg.actor.send_sequences
    seqs = synthetic_sequences(
        max(rc.min_size, 4 * cfg.learn.batch_size),
        rc.seq_len,
        cfg.env.frame_size,
        core.state_size,
        num_actions=cfg.env.num_actions,
    )
    for i in range(0, len(seqs), per_msg):
        core.ingest([codec.encode_experience(f"bench-{i}", seqs[i : i + per_msg], cfg.env.scenario)])
    if not core.learning:
        raise RuntimeError("bench learner: the learner refused the synthetic experience")
    return core


def update_step(core: Any) -> Callable[[], None]:
    def step() -> None:
        core.train_once()
        if core.learner.updates % core.cfg.learn.publish_every == 0:
            core.encode_weights()

    return step


def gemm_side(n: int) -> tuple[Callable[[], Any], float]:
    """A float32 ``n x n`` matmul and its FLOPs (2 n^3)."""
    import torch

    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    out = torch.empty(n, n)
    return (lambda: torch.mm(a, b, out=out)), 2.0 * n**3


def update_flops(core: Any) -> float:
    """FLOPs of one update's arithmetic, counted on the reference layers (``nn.Conv2d``, ncps's LTC):
    the online network's forward and backward and the target's forward over one sampled batch. Matmuls
    and convolutions are counted, elementwise operations not (ncps's LTC is elementwise: its ~2 MFLOP an
    update are left out, as are BatchNorm and the pools)."""
    from torch.utils.flop_counter import FlopCounterMode

    batch = core.replay.sample(core.cfg.learn.batch_size)
    model_cfg = core.cfg.model
    online = reference_model(core.learner.online, model_cfg).train()
    target = reference_model(core.learner.target, model_cfg).eval().requires_grad_(False)
    with FlopCounterMode(display=False) as counter:
        q, _ = online(batch.obs, batch.state)
        # with gradients enabled, as the plain layers run (without, PaperCNN takes its fused eval path,
        # which skips the two rows and columns of conv 2 that never reach the output); nothing is recorded
        # since no input or parameter of the target needs a gradient
        target(batch.obs, batch.state)
        q.sum().backward()
    return float(counter.get_total_flops())


def reference_model(model: Any, model_cfg: ModelConfig) -> Any:
    """A copy of ``model`` (same weights) built from the reference layers this project replaced:
    ncps's LTC instead of :class:`~common.agent.ltc.FastLTC`, ``nn.Conv2d`` and ``nn.MaxPool2d`` instead of
    the CNN's fast paths. The 'before' side of an in-process before/after comparison."""
    import copy

    from ncps.torch import LTC
    from torch import nn

    from common.agent.ltc import FastLTC
    from common.agent.models import make_wiring

    ref = copy.deepcopy(model)
    layers = ref.cnn.layers
    for i, layer in enumerate(layers):
        if isinstance(layer, nn.Conv2d) and type(layer) is not nn.Conv2d:
            (kh, kw), (sh, sw) = layer.kernel_size, layer.stride
            plain = nn.Conv2d(layer.in_channels, layer.out_channels, (kh, kw), (sh, sw))
            plain.load_state_dict(layer.state_dict())
            layers[i] = plain
        elif isinstance(layer, nn.MaxPool2d) and type(layer) is not nn.MaxPool2d:
            layers[i] = nn.MaxPool2d(layer.kernel_size)
    rnn = getattr(ref, "rnn", None)
    if isinstance(rnn, FastLTC):
        plain = LTC(
            rnn.input_size, make_wiring(model_cfg), batch_first=True, ode_unfolds=model_cfg.ode_unfolds
        )
        plain.load_state_dict(rnn.state_dict())
        ref.rnn = plain
    return ref.train(model.training)


@contextlib.contextmanager
def baseline_child(tree: Path, cfg: Config, cfg_path: Path) -> Iterator[Callable[[], None]]:
    """The baseline tree's learner core in a child process; yields a call that runs one update there."""
    cfg_path.write_text(json.dumps(cfg.to_dict()))
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.Popen(
        [sys.executable, "-c", _DRIVER, str(cfg_path)],
        cwd=tree,
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdin is not None and proc.stdout is not None
    stdin, stdout = proc.stdin, proc.stdout
    try:
        ready = stdout.readline().split()
        if not ready or ready[0] != "ready" or not Path(ready[1]).is_relative_to(tree):
            raise SystemExit(f"ncpdoom bench learner: the baseline did not start from {tree}: {ready}")

        def step() -> None:
            stdin.write("\n")
            stdin.flush()
            if stdout.readline().strip() != "ok":
                raise RuntimeError("bench learner: the baseline child stopped")

        yield step
    finally:
        with contextlib.suppress(OSError):
            stdin.close()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def bench_devices(args: argparse.Namespace, cfg: Config) -> Result:
    """The learner's update step (``LearnerCore.train_once``: replay sampling, the batch moved to the
    device through pinned memory, the double-DQN update, the priority write-back; a weights encoding
    from a CPU copy every ``publish_every`` updates) on ``--device`` against the same on the CPU, in
    alternating rounds, for each of ``--models``; peak GPU memory of each model's GPU side. Without a
    GPU (``--device auto`` on a CPU machine) only the CPU side runs, and the result says so."""
    import torch

    from common.learning.device import DeviceError, select_device
    from common.learning.learner import LearnerCore

    try:
        choice = select_device(args.device)
    except DeviceError as exc:
        raise SystemExit(f"ncpdoom bench learner: {exc}") from None
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    round_s, rounds = sizes(args, 3.0, 5, 0.05, 1)
    if args.quick:
        cfg = with_fields(cfg, learn={"batch_size": 2}, replay={"min_size": 4, "capacity": 64, "seq_len": 4})
    sides = {"cpu": "cpu"} if not choice.is_cuda else {"cpu": "cpu", "gpu": str(choice.device)}
    lc, rc = cfg.learn, cfg.replay
    per_update = lc.batch_size * rc.seq_len
    results: dict[str, Any] = {}
    rows = []
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        for model in progress(models, "bench learner", "model"):
            services: dict[str, LearnerCore] = {}
            for side, spec in sides.items():
                scfg = with_fields(cfg, model={"name": model}, learn={"device": spec})
                svc = LearnerCore(scfg, Path(tmp) / f"{model}-{side}")
                seqs = synthetic_sequences(
                    max(rc.min_size, 4 * lc.batch_size),
                    rc.seq_len,
                    cfg.env.frame_size,
                    svc.learner.online.state_size,
                    num_actions=cfg.env.num_actions,
                )
                per_msg = cfg.actor.send_sequences
                for i in range(0, len(seqs), per_msg):
                    svc.ingest(
                        [codec.encode_experience(f"bench-{i}", seqs[i : i + per_msg], cfg.env.scenario)]
                    )
                services[side] = svc
            if choice.is_cuda:
                torch.cuda.reset_peak_memory_stats(choice.device)

            def step(svc: LearnerCore) -> Callable[[], None]:
                def once() -> None:
                    svc.train_once()
                    if svc.learner.updates % lc.publish_every == 0:
                        svc.encode_weights()
                    if svc.device.is_cuda:
                        torch.cuda.synchronize(svc.device.device)

                return once

            timing = interleave(
                {side: step(svc) for side, svc in services.items()}, rounds=rounds, round_s=round_s, warmup=3
            )
            entry: dict[str, Any] = {}
            for side, svc in services.items():
                wall = timing[side].wall_s
                entry[side] = {
                    "device": svc.device.name,
                    "ms_per_update": 1e3 * wall,
                    "updates_per_s": 1.0 / wall,
                    "seq_steps_per_s": per_update / wall,
                }
                rows.append((model, side, svc.device.name, 1e3 * wall, 1.0 / wall, per_update / wall))
            if choice.is_cuda:
                entry["gpu"]["peak_memory_mib"] = torch.cuda.max_memory_allocated(choice.device) / 2**20
                entry["speedup"] = timing["cpu"].wall_s / timing["gpu"].wall_s
            results[model] = entry
    speedups = [e["speedup"] for e in results.values() if "speedup" in e]
    result = {
        "name": "learner",
        "compare": "devices",
        "device": choice.name,
        "gpu": choice.is_cuda,
        "batch_size": lc.batch_size,
        "seq_len": rc.seq_len,
        "models": results,
        "ratio": min(speedups) if speedups else None,
    }
    table = format_table(("model", "side", "device", "ms/update", "updates/s", "seq-steps/s"), rows)
    if choice.is_cuda:
        peaks = ", ".join(f"{m} {e['gpu']['peak_memory_mib']:.0f} MiB" for m, e in results.items())
        table += f"\npeak GPU memory: {peaks}\nratio: the smallest GPU-over-CPU speedup of the models"
    else:
        table += "\nno GPU here: only the CPU side ran (ratio: none)"
    table += (
        f"\nbatch {lc.batch_size} x {rc.seq_len} sequence-steps per update, float32 (TF32 allowed on GPU)"
    )
    return result, table
