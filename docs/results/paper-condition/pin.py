"""Write the settings every run of the paper-condition plan reads (``compare --config FILE``).

Each file holds every field of the sections that decide what is learnt (env, model, replay, learn,
explore, actor) at the value it has for basic today, so that a later change of a default, or of basic's
scenario settings, cannot change the experiment between its stages. Left out are the fields each run
sets itself (the head, the seeds, the snapshot interval) and what only decides where and how fast it
runs (the sections net, monitor and infer, the learner's device and threads, the checkpoint interval).

    python docs/results/paper-condition/pin.py          # writes settings.json and paper-exact.json
    python docs/results/paper-condition/pin.py --check  # exit 1 if a file misses a field or does not load

Once a stage has run, the files are not rewritten: ``--check`` fails when a new field appears that they
do not pin (add it at the value the runs had), and lists, without failing, the pinned values that
today's defaults no longer give.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2]))

from common.config import Config, load_config  # noqa: E402

SECTIONS = ("env", "model", "replay", "learn", "explore", "actor")
PER_RUN = {  # set by compare for each run, or by the plan's stage
    "model.name",
    "learn.seed",
    "actor.seed",
    "learn.snapshot_every",
}
OPERATIONAL = {  # where and how fast, not what is learnt
    "learn.device",
    "learn.threads",
    "learn.checkpoint_every_s",
    "actor.threads",
    "actor.idle_priority",
    "actor.parallel_envs",
}
# Both arms: the paper's condition (train clean on the paper's 320x240 RGB state).
CONDITION = {
    "env.scenario": "basic",
    "env.frame_source": "paper",
    "env.noise_sigma": 0.0,
    "env.noise_sigma_max": 0.0,
}
# The paper-exact arm: what the paper and its published code set that this codebase can set too
# (PLAN.md lists what it cannot).
PAPER_EXACT = {
    "env.reward": "success",  # 1 on the kill, else 0 (paper §3.1.3)
    "env.frame_skip": 1,  # one tic per action (the published State node)
    "learn.gamma": 0.95,
    "learn.lr": 5e-4,
    "learn.adam_eps": 1e-7,  # Keras's Adam default
    "learn.batch_size": 32,
    "learn.n_step": 1,  # keras-rl2's DQN: one-step targets
    "learn.double_dqn": False,
    "learn.target_update": "soft",
    "learn.target_tau": 1e-3,
    "replay.prioritized": False,  # uniform replay
    "replay.min_size": 2000,  # about keras-rl's 20,000-step warm-up in the published log, in sequences of 10
    "explore.temperature_start": 0.2,  # the published training script's fixed tau
    "explore.temperature_end": 0.2,
    "explore.actor_spread": 0.0,
}
ARMS = {"settings.json": CONDITION, "paper-exact.json": {**CONDITION, **PAPER_EXACT}}


def pinned(cfg: Config) -> dict[str, dict[str, Any]]:
    """The pinned fields of ``cfg``, as the nested tree a config file holds."""
    tree = cfg.to_dict()
    out: dict[str, dict[str, Any]] = {}
    for section in SECTIONS:
        out[section] = {
            name: value
            for name, value in tree[section].items()
            if f"{section}.{name}" not in PER_RUN | OPERATIONAL
        }
    return out


def render(overrides: dict[str, Any]) -> str:
    cfg = load_config(None, overrides, environ={})
    return json.dumps(pinned(cfg), indent=2, sort_keys=True) + "\n"


def missing_and_changed(name: str, overrides: dict[str, Any]) -> tuple[list[str], list[str]]:
    """The fields ``name`` does not pin, and those it pins at another value than today's defaults give;
    raises ConfigError when the file does not load."""
    path = HERE / name
    committed = json.loads(path.read_text())
    load_config(path, environ={})  # every value valid for the fields as they are now
    today = pinned(load_config(None, overrides, environ={}))
    missing = [f"{s}.{k}" for s in SECTIONS for k in today[s] if k not in committed.get(s, {})]
    changed = [
        f"{s}.{k}: {committed[s][k]!r} (today {today[s][k]!r})"
        for s in SECTIONS
        for k in today[s]
        if k in committed.get(s, {}) and committed[s][k] != today[s][k]
    ]
    return missing, changed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--check", action="store_true", help="check the committed files; write nothing")
    args = parser.parse_args(argv)
    bad = 0
    for name, overrides in ARMS.items():
        if not args.check:
            (HERE / name).write_text(render(overrides))
            print(f"wrote {HERE / name}")
            continue
        missing, changed = missing_and_changed(name, overrides)
        for line in changed:
            print(f"{name}: pinned {line}")
        if missing:
            print(f"{name}: does not pin {', '.join(missing)}")
            bad += 1
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
