"""``ncpdoom bench actor``: the real actor process against bare ViZDoom, in alternating phases.

The actor (``python -m services.actor``) publishes to a Zenoh subscriber in this process, which also
holds a learner's liveliness token (an actor holds its experience back while no learner is alive).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Config, EnvConfig
from common.wire import codec, keys
from services import procs
from services.bench.shared import STOP_S, Result, format_table, net, progress, router, sizes, with_fields
from services.bus import free_tcp_endpoint, open_session


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """The real actor process (``python -m services.actor``, publishing to a Zenoh subscriber in this
    process) against bare ViZDoom stepped here, with the same resolution, frame skip and number of
    games, stepped as the actor steps them (on threads with ``actor.parallel_envs``; then also in turn,
    one game after another on one thread), in alternating phases: raw, actor, raw, actor, ..., raw.
    Between its phases the actor is paused (SIGSTOP), so the two sides never share the CPU. The actor's
    rate comes from its own heartbeats (sender-timed step counts) inside each phase; the ratio is the
    median actor phase over the median raw phase (of the games stepped as the actor steps them)."""
    import psutil

    phase_s, rounds = sizes(args, 6.0, 5, 3.0, 1)
    n_envs = cfg.actor.envs
    run_name = f"bench-actor-{os.getpid()}"
    actor_id = "bench-actor-0"
    endpoint = free_tcp_endpoint()
    # nice 0: the raw side runs at this process's priority; the actor must too for a fair ratio.
    acfg = with_fields(
        cfg,
        actor={"nice": 0, "weights_timeout_s": 0.5},
        net={"connect": [endpoint], "run": run_name, "connect_timeout_s": 20.0},
    )
    beats: list[tuple[float, int]] = []
    exp = {"messages": 0, "bytes": 0}
    lock = threading.Lock()

    def on_beat(sample: Any) -> None:
        try:
            hb = codec.decode_heartbeat(sample.payload.to_bytes())
        except codec.WireError:
            return
        with lock:
            beats.append((hb.time, hb.env_steps))

    def on_experience(sample: Any) -> None:
        n = len(sample.payload.to_bytes())
        with lock:
            exp["messages"] += 1
            exp["bytes"] += n

    raw = RawDoom(cfg.env, n_envs, seed=1)
    raw_rates: list[float] = []  # the games stepped as the actor steps them (actor.parallel_envs)
    turn_rates: list[float] = []  # stepped in turn on one thread (this benchmark's raw side until now)
    parallel = cfg.actor.parallel_envs
    actor_rates: list[float] = []
    cpu = {"python": 0.0, "engines": 0.0}
    actor_s = 0.0
    exp_total = {"messages": 0, "bytes": 0}
    try:
        with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp, router(endpoint):
            cfg_path = Path(tmp) / "actor.json"
            acfg.save(cfg_path)
            with open_session(net(endpoint, run_name)) as session:
                subs = [
                    session.declare_subscriber(keys.heartbeat(run_name, "actor", actor_id), on_beat),
                    session.declare_subscriber(keys.experience(run_name, actor_id), on_experience),
                ]
                # the actor holds its experience back while no learner is alive: this process stands in
                token = session.liveliness().declare_token(keys.alive(run_name, keys.ROLE_LEARNER, "bench"))
                argv = [sys.executable, "-m", "services.actor", "--config", str(cfg_path), "--id", actor_id]
                proc = procs.start(argv, stderr=None, cwd=tmp)  # its warnings and errors reach stderr
                ps = psutil.Process(proc.pid)
                try:
                    procs.wait_until(lambda: any(s > 0 for _, s in beats), "the actor's first steps", 120.0)
                    time.sleep(2.0 if args.quick else 4.0)  # warm-up
                    os.kill(proc.pid, signal.SIGSTOP)
                    for _ in progress(range(rounds), "bench actor", "round"):
                        raw_rates.append(raw.run(phase_s, parallel=parallel)["steps_per_s"])
                        if parallel:
                            turn_rates.append(raw.run(phase_s)["steps_per_s"])
                        with lock:
                            exp0 = dict(exp)
                        cpu0 = _tree_cpu(ps)
                        t0 = time.time()
                        os.kill(proc.pid, signal.SIGCONT)
                        time.sleep(phase_s)
                        os.kill(proc.pid, signal.SIGSTOP)
                        t1 = time.time()
                        cpu1 = _tree_cpu(ps)
                        time.sleep(0.3)  # the last beats of the phase arrive
                        with lock:
                            inside = [b for b in beats if t0 + 0.05 < b[0] < t1]
                            exp1 = dict(exp)
                        if len(inside) >= 2 and inside[-1][0] > inside[0][0]:
                            span = inside[-1][0] - inside[0][0]
                            actor_rates.append((inside[-1][1] - inside[0][1]) / span)
                        for k in cpu:
                            cpu[k] += cpu1[k] - cpu0[k]
                        for k in exp_total:
                            exp_total[k] += exp1[k] - exp0[k]
                        actor_s += t1 - t0
                    raw_rates.append(raw.run(phase_s, parallel=parallel)["steps_per_s"])
                finally:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(proc.pid, signal.SIGCONT)
                    procs.stop(proc, STOP_S, name="actor")
                    entities: list[Any] = [*subs, token]
                    for entity in entities:
                        entity.undeclare()
    finally:
        raw.close()
    if not actor_rates:
        raise RuntimeError("bench actor: no actor phase had two heartbeats; use longer --seconds")
    actor_rate = statistics.median(actor_rates)
    raw_rate = statistics.median(raw_rates)
    turn_rate = statistics.median(turn_rates) if turn_rates else raw_rate
    result: dict[str, Any] = {
        "name": "actor",
        "envs": n_envs,
        "resolution": cfg.env.resolution,
        "frame_skip": cfg.env.frame_skip,
        "phase_s": phase_s,
        "parallel_envs": parallel,
        "raw_steps_per_s": raw_rates,
        "raw_in_turn_steps_per_s": turn_rates or raw_rates,
        "actor_steps_per_s": actor_rates,
        "raw_median": raw_rate,
        "raw_in_turn_median": turn_rate,
        "ratio_to_raw_in_turn": actor_rate / turn_rate,
        "actor_median": actor_rate,
        "experience_msgs_per_s": exp_total["messages"] / actor_s,
        "experience_mb_per_s": exp_total["bytes"] / actor_s / 1e6,
        "actor_cpu": {k: v / actor_s for k, v in cpu.items()},
        "ratio": actor_rate / raw_rate,
        "goal": {"ratio_at_least": 0.7},
    }
    rows = [("raw ViZDoom" + (", threads" if parallel else ""), *raw_rates)]
    if turn_rates:
        rows.append(("raw ViZDoom, in turn", *turn_rates))
    rows.append(("actor process", *actor_rates))
    width = max(len(r) - 1 for r in rows)
    rows = [(*r, *([None] * (width + 1 - len(r)))) for r in rows]
    header = ("side", *(f"phase {i + 1}" for i in range(width)))
    table = format_table(header, rows)
    c = result["actor_cpu"]
    table += (
        f"\nenv steps/s; medians: actor {actor_rate:,.0f}, raw {raw_rate:,.0f}, ratio {result['ratio']:.3f} "
        f"(raw stepped in turn: {turn_rate:,.0f}, ratio {result['ratio_to_raw_in_turn']:.3f}). "
        f"{n_envs} envs, {cfg.env.resolution}, frame skip {cfg.env.frame_skip}; actor CPU per wall second: "
        f"python {c['python']:.2f}, engines {c['engines']:.2f}; experience "
        f"{result['experience_msgs_per_s']:.1f} msg/s, {result['experience_mb_per_s']:.2f} MB/s"
    )
    return result, table


def _tree_cpu(ps: Any) -> dict[str, float]:
    """CPU seconds of a process (user+system) and of its live children (the ViZDoom engines)."""
    own = ps.cpu_times()
    kids = 0.0
    for child in ps.children(recursive=True):
        with contextlib.suppress(Exception):
            t = child.cpu_times()
            kids += t.user + t.system
    return {"python": own.user + own.system, "engines": kids}


class RawDoom:
    """Bare ViZDoom: ``n_envs`` games of the basic scenario with the env's own settings (resolution,
    GRAY8, frame skip), random actions, reading each frame's screen buffer; no preprocessing, no model.
    :meth:`run` steps them for a while, in turn on one thread or (``parallel``) all at once, the first
    on the calling thread and the others on worker threads, as the actor steps its games
    (:class:`~common.agent.acting.EnvStepper`); it returns the rate. The games stay up between runs (idle
    engines cost nothing), so runs can alternate with another side."""

    def __init__(self, env_cfg: EnvConfig, n_envs: int, seed: int = 0) -> None:
        from common.env.doom import DoomEnv

        self._skip = env_cfg.frame_skip
        self._envs = [DoomEnv(env_cfg, seed=seed + i) for i in range(n_envs)]
        self._buttons = self._envs[0].buttons  # the scenario's one-hot actions (basic: BUTTONS)
        self._games = [e.game for e in self._envs]
        for game in self._games:
            game.new_episode()
        self._actions = np.random.default_rng(seed).integers(0, len(self._buttons), size=1 << 16)
        self._j = 0
        self._pool: ThreadPoolExecutor | None = None

    def _step(self, game: Any, action: int) -> None:
        game.make_action(self._buttons[action], self._skip)
        if game.is_episode_finished():
            game.new_episode()
        else:
            game.get_state().screen_buffer  # noqa: B018 (the frame is read, as the env does)

    def run(self, seconds: float, parallel: bool = False) -> dict[str, float]:
        games, actions = self._games, self._actions
        if parallel and len(games) > 1 and self._pool is None:
            self._pool = ThreadPoolExecutor(len(games) - 1, thread_name_prefix="raw-env")
        pool = self._pool if parallel else None
        steps, j = 0, self._j
        w0, c0 = time.perf_counter(), time.process_time()
        while True:
            if pool is None:
                for game in games:
                    self._step(game, int(actions[j & 0xFFFF]))
                    j += 1
            else:
                futures = [
                    pool.submit(self._step, game, int(actions[(j + i) & 0xFFFF]))
                    for i, game in enumerate(games[1:], start=1)
                ]
                self._step(games[0], int(actions[j & 0xFFFF]))
                for f in futures:
                    f.result()
                j += len(games)
            steps += len(games)
            if steps % 64 < len(games) and time.perf_counter() - w0 >= seconds:
                break
        self._j = j
        wall = time.perf_counter() - w0
        return {
            "steps": float(steps),
            "seconds": wall,
            "steps_per_s": steps / wall,
            "cpu_share": (time.process_time() - c0) / wall,
        }

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        for e in self._envs:
            e.close()
