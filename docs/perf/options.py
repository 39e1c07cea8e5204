"""The options for a faster learner update, measured side by side (docs/performance.md, "The learner's
update"): what was kept and what was not. Run from the checkout:

    .venv/bin/python docs/perf/options.py --json docs/perf/learner-options.json

Each comparison times its sides in alternating rounds (services.bench.shared.interleave) on the learner's
shapes (batch 16 x 11 frames, one torch thread):

* cnn: the paper's CNN for one update (online forward and backward, target forward): the plain layers
  against the fused pass of common/agent/cnn_pair.py;
* target_batchnorm: the target's two BatchNorms (eval) on the update's pooled maps, against the fused
  pass: what folding them into the next layer could save at most;
* ltc: the NCP head for one update: its training forward and backward and the target's forward one
  after the other, against FastLTC.forward_pair;
* adam: one optimiser step over the NCP model's parameters: the per-parameter loop, foreach, fused;
* threads: LearnerCore.train_once at 1 and 2 torch threads;
* allocator: the service's loop (a fresh experience message decoded into replay, then train_once) in
  a child process with glibc's thresholds as they come and with its mmap and trim thresholds raised to
  1 GiB, so that freed buffers are reused (ms and page faults per update, three children each, in turn);
* compile: torch.compile of the plain CNN (its compile time, then forward+backward against eager).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from common.agent.cnn_pair import paired_features  # noqa: E402
from common.agent.models import build_model  # noqa: E402
from common.config import load_config  # noqa: E402
from services.bench.learner import reference_model  # noqa: E402
from services.bench.shared import interleave, machine, synthetic_sequences  # noqa: E402

N_FRAMES = 176  # 16 sequences of 11 frames

_CHILD = r"""
import json, resource, sys, tempfile, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
if sys.argv[2] == "keep":  # glibc's mmap (-3) and trim (-1) thresholds at 1 GiB: freed buffers are reused
    import ctypes, ctypes.util
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    assert libc.mallopt(-3, 1 << 30) and libc.mallopt(-1, 1 << 30)
from services.bench.shared import synthetic_sequences
from common.wire import codec
from common.config import load_config
from common.learning.learner import LearnerCore
cfg = load_config()
core = LearnerCore(cfg, Path(tempfile.mkdtemp()))
seqs = synthetic_sequences(64, cfg.replay.seq_len, cfg.env.frame_size, core.state_size)
for i in range(0, 64, 4):
    core.ingest([codec.encode_experience(f"x{i}", seqs[i : i + 4], "basic")])
sent = [0]
def update():  # as the service: a fresh experience message decoded into replay, then an update
    batch = seqs[4 * (sent[0] % 16) : 4 * (sent[0] % 16) + 4]
    for seq in batch:
        seq.policy_version = core.policy_version
    sent[0] += 1
    core.ingest([codec.encode_experience(f"y{sent[0]}", batch, "basic")])
    core.train_once()
for _ in range(10):
    update()
n = 40
f0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
for _ in range(n):
    update()
t1, f1 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF).ru_minflt
print(json.dumps({"ms": 1e3 * (t1 - t0) / n, "faults": (f1 - f0) / n}))
"""


def timed(sides: dict[str, Any], rounds: int, round_s: float) -> dict[str, float]:
    return {k: 1e3 * v.wall_s for k, v in interleave(sides, rounds=rounds, round_s=round_s).items()}


def cnn_sides(frames: torch.Tensor) -> dict[str, Any]:
    cfg = load_config()
    online = build_model(cfg.model).cnn.train()
    target = copy.deepcopy(online).eval()
    plain_online = reference_model(build_model(cfg.model), cfg.model).cnn.train()
    plain_target = copy.deepcopy(plain_online).eval()

    def plain() -> None:
        plain_online(frames).sum().backward()
        with torch.no_grad():  # the layers themselves: PaperCNN's own forward would take the fused path
            plain_target.layers(frames.unsqueeze(1).float().div_(255.0))

    def fused() -> None:
        features, _ = paired_features(online, target, frames)
        features.sum().backward()

    return {"plain layers": plain, "fused pass": fused}


def target_batchnorm_sides(frames: torch.Tensor) -> dict[str, Any]:
    """What folding the target's BatchNorm could save at most: its two BatchNorms (eval) on the update's
    pooled maps, against the whole fused CNN pass."""
    cfg = load_config()
    online = build_model(cfg.model).cnn.train()
    target = copy.deepcopy(online).eval()
    bn1, bn2 = target.layers[3], target.layers[7]
    maps1, maps2 = torch.randn(len(frames), 10, 14, 14), torch.randn(len(frames), 20, 2, 2)

    def fused() -> None:
        features, _ = paired_features(online, target, frames)
        features.sum().backward()

    def batchnorms() -> None:
        with torch.no_grad():
            bn1(maps1)
            bn2(maps2)

    return {"fused pass": fused, "the target's BatchNorms": batchnorms}


def ltc_sides() -> dict[str, Any]:
    cfg = load_config()
    model = build_model(cfg.model)
    online, target = model.rnn, copy.deepcopy(model.rnn)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(16, 11, 80, generator=g, requires_grad=True)
    xt = torch.randn(16, 11, 80, generator=g)
    h = torch.rand(16, online.state_size, generator=g)

    def separate() -> None:
        q, _ = online(x, h)
        with torch.no_grad():
            target(xt, h)
        q.sum().backward()

    def paired() -> None:
        q, _ = online.forward_pair(target, x, xt, h)
        q.sum().backward()

    return {"separate": separate, "paired loop": paired}


def adam_sides() -> dict[str, Any]:
    params = [p for p in build_model(load_config().model).parameters() if p.requires_grad]
    for p in params:
        p.grad = torch.randn_like(p)
    kinds = {"loop": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}
    optimizers = {k: torch.optim.Adam(params, lr=1e-3, eps=1e-5, **kw) for k, kw in kinds.items()}
    return {k: opt.step for k, opt in optimizers.items()}


def thread_sides() -> dict[str, Any]:
    from common.learning.learner import LearnerCore
    from common.wire import codec

    cfg = load_config()
    core = LearnerCore(cfg, Path(tempfile.mkdtemp(prefix="ncpdoom-options-")))
    seqs = synthetic_sequences(64, cfg.replay.seq_len, cfg.env.frame_size, core.state_size)
    for i in range(0, 64, 4):
        core.ingest([codec.encode_experience(f"x{i}", seqs[i : i + 4], "basic")])

    def at(n: int) -> Any:
        def step() -> None:
            torch.set_num_threads(n)
            core.train_once()

        return step

    return {"1 thread": at(1), "2 threads": at(2)}


def allocator(children: int) -> dict[str, dict[str, float]]:
    runs: dict[str, list[dict[str, float]]] = {"as they come": [], "keep_freed_memory": []}
    for i in range(2 * children):
        keep = i % 2 == 1
        out = subprocess.run(
            [sys.executable, "-c", _CHILD, str(ROOT), "keep" if keep else "default"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        runs["keep_freed_memory" if keep else "as they come"].append(json.loads(out.strip().splitlines()[-1]))
    return {
        k: {
            "ms_per_update": statistics.median(r["ms"] for r in v),
            "faults_per_update": statistics.median(r["faults"] for r in v),
        }
        for k, v in runs.items()
    }


def compile_cnn(frames: torch.Tensor, rounds: int, round_s: float) -> dict[str, float]:
    import os

    # a cache of its own: an earlier compile of the same graph would make the compile time look short
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="ncpdoom-inductor-")
    os.environ["TORCHINDUCTOR_FX_GRAPH_CACHE"] = "0"
    cnn = build_model(load_config().model).cnn.train()
    eager = copy.deepcopy(cnn)
    compiled = torch.compile(cnn)
    t0 = time.perf_counter()
    compiled(frames).sum().backward()
    compile_s = time.perf_counter() - t0
    ms = timed(
        {
            "compiled": lambda: compiled(frames).sum().backward(),
            "eager": lambda: eager(frames).sum().backward(),
        },
        rounds,
        round_s,
    )
    return {"compile_s": compile_s, **{f"{k}_ms": v for k, v in ms.items()}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--seconds", type=float, default=1.0, help="per side and round")
    parser.add_argument("--no-compile", action="store_true", help="skip torch.compile (about a minute)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    frames = torch.randint(0, 256, (N_FRAMES, 85, 85), dtype=torch.uint8)
    r, s = args.rounds, args.seconds
    result: dict[str, Any] = {
        "name": "learner-options",
        "cnn_ms": timed(cnn_sides(frames), r, s),
        "target_batchnorm_ms": timed(target_batchnorm_sides(frames), r, s / 2),
        "ltc_ms": timed(ltc_sides(), r, s),
        "adam_ms": timed(adam_sides(), r, s / 4),
        "update_threads_ms": timed(thread_sides(), r, s),
        "allocator": allocator(3),
    }
    torch.set_num_threads(1)
    if not args.no_compile:
        result["compile_cnn"] = compile_cnn(frames, r, s)
    result["machine"] = machine()
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
