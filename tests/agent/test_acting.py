"""The vector actor on real ViZDoom: environments stepped on threads give what stepping them in turn gives."""

from __future__ import annotations

import dataclasses
import threading

import msgspec
import numpy as np
import pytest
import torch

from common.agent.acting import EnvStepper, VectorActor
from common.config import load_config
from common.env.doom import DoomEnv


def _play(parallel: bool, steps: int, **overrides: object) -> tuple[list, list, list[list[float]]]:
    """``steps`` vector steps of 3 basic envs: (sequences, episode records, each env's sigmas by episode)."""
    over = {"actor.envs": 3, "actor.parallel_envs": parallel, "actor.eval_share": 0.3, **overrides}
    cfg = load_config(overrides=over, environ={})
    torch.manual_seed(0)
    actor = VectorActor(cfg, seed=5)
    sigmas = [[env.noise_sigma] for env in actor.envs]
    sequences, records = [], []
    try:
        for _ in range(steps):
            new, finished = actor.step()
            sequences += new
            records += finished
            for i, env in enumerate(actor.envs):
                if env._steps == 0:  # reset by this step: a new episode and its own sigma
                    sigmas[i].append(env.noise_sigma)
    finally:
        actor.close()
    return sequences, records, sigmas


def _env_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("env")]


def test_threads_step_every_env_exactly_as_stepping_them_in_turn() -> None:
    seq_a, rec_a, _ = _play(True, 160)
    seq_b, rec_b, _ = _play(False, 160)
    assert _env_threads() == []  # close() stops the worker threads
    assert len(rec_a) >= 4 and {r.mode for r in rec_a} == {"train", "eval"}
    untimed = [msgspec.structs.replace(r, time=0.0) for r in rec_a]
    assert untimed == [msgspec.structs.replace(r, time=0.0) for r in rec_b]
    assert len(seq_a) == len(seq_b) > 0
    for a, b in zip(seq_a, seq_b):
        for field in dataclasses.fields(a):
            x, y = getattr(a, field.name), getattr(b, field.name)
            assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y, field.name


def test_an_episode_record_carries_the_sigma_of_its_own_episode() -> None:
    # With a sigma range every reset draws a new sigma; the record must not take the next episode's.
    _, records, sigmas = _play(True, 160, **{"env.noise_sigma": 0.0, "env.noise_sigma_max": 50.0})
    assert len(records) >= 4
    recorded = sorted(r.noise_sigma for r in records)
    drawn = sorted(s for env_sigmas in sigmas for s in env_sigmas[: len(env_sigmas) - 1])
    assert recorded == drawn  # every finished episode's own sigma, none of the unfinished ones'
    assert len(set(recorded)) == len(recorded)


def test_a_worker_s_error_is_raised_after_every_env_has_stepped() -> None:
    cfg = load_config(environ={})
    envs = [DoomEnv(cfg.env, seed=i) for i in range(3)]
    stepper = EnvStepper(envs)
    try:
        for env in envs:
            env.reset()
        with pytest.raises(ValueError, match="got 7"):
            stepper.step([0, 7, 1])  # env 1 (a worker) refuses its action; env 2 (a worker) steps
        assert [env._steps for env in envs] == [1, 0, 1]
        with pytest.raises(ValueError, match="got 9"):
            stepper.step([9, 8, 1])  # the calling thread's error wins over a worker's
        assert envs[2]._steps == 2
    finally:
        stepper.close()
        for env in envs:
            env.close()
    assert _env_threads() == []
