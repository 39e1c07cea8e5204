"""``ncpdoom actor --inference remote``: a thin State node that only steps the game.

Each step sends the preprocessed frame (plus the reward and end flags of the previous action) to the
inference service and waits for the action: a put on ``state/<actor>/obs`` answered on
``ai/<actor>/action`` (``--remote-transport pubsub``, the default: the faster in ``ncpdoom bench
remote``) or a Zenoh query per step (``query``). A reply
later than ``actor.remote_timeout_s`` is asked for again (the service answers a repeat from its cache),
and after ``actor.remote_retries`` repeats the actor plays a random action (counted). Imports neither
torch nor ncps. Like a local actor, it stops stepping while the learner's replay-ratio limiter says hold
(``ai/pace``), beating its heartbeat meanwhile; ``infer`` then simply gets no observations from it.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import queue
import time

import numpy as np
import zenoh

from common.config import Config
from common.env.doom import DoomEnv
from common.wire import admission, codec, keys, schema
from services import procs
from services.actor.steptiming import StepTimer
from services.bus import MSGPACK, json_publisher, process_id
from services.runtime import Runtime

log = logging.getLogger("ncpdoom.actor.remote")


class RemotePolicy:
    """Asks the inference service for one action per step, with timeout, retry and random fallback."""

    def __init__(self, session: zenoh.Session, cfg: Config, actor_id: str, transport: str, seed: int) -> None:
        self.session = session
        self.cfg = cfg
        self.actor_id = actor_id
        self.transport = transport
        self.key = keys.obs(cfg.net.run, actor_id)
        self.rng = np.random.default_rng(seed)
        self.rejects = admission.RejectCounter(log)
        self.timeouts = 0  # requests not answered in time (each retried or fallen back)
        self.fallbacks = 0  # random actions played because no answer came
        self.timer = StepTimer()  # round trips and steps/s, for --json
        self._replies: queue.Queue[bytes] = queue.Queue(maxsize=64)
        if transport == "pubsub":
            self._pub = session.declare_publisher(self.key, encoding=MSGPACK)
            self._sub = session.declare_subscriber(keys.action(cfg.net.run, actor_id), self._on_reply)

    def _on_reply(self, sample: zenoh.Sample) -> None:
        if len(sample.payload) > codec.MAX_STEP_BYTES:  # the decoder would refuse it: never queued
            self.rejects.reject("action", f"reply of {len(sample.payload)} bytes, over the limit")
            return
        with contextlib.suppress(queue.Full):  # only late duplicates pile up; their step is over
            self._replies.put_nowait(sample.payload.to_bytes())

    def _ask_once(self, payload: bytes, step: int) -> codec.ActionMsg | None:
        timeout = self.cfg.actor.remote_timeout_s
        if self.transport == "query":
            deadline = time.monotonic() + timeout
            for reply in self.session.get(self.key, payload=payload, encoding=MSGPACK, timeout=timeout):
                if reply.ok is None:
                    continue
                msg = self._decode(reply.ok.payload.to_bytes())
                if msg is not None and msg.step == step:
                    return msg
            # No queryable at all answers at once: wait out the timeout rather than spin on random actions.
            time.sleep(max(0.0, deadline - time.monotonic()))
            return None
        self._pub.put(payload)
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                msg = self._decode(self._replies.get(timeout=left))
            except queue.Empty:
                break
            if msg is not None and msg.step == step:
                return msg
        return None

    def _decode(self, payload: bytes) -> codec.ActionMsg | None:
        try:
            msg = codec.decode_action(payload, self.cfg.env.num_actions)
        except codec.WireError as exc:
            self.rejects.reject("action", exc)
            return None
        return msg if msg.actor == self.actor_id else None

    def act(self, obs: codec.ObsMsg) -> codec.ActionMsg | None:
        """The service's answer, or None after the retries (the caller plays a random action)."""
        payload = codec.encode_obs(obs)
        start = time.monotonic()
        for _ in range(1 + self.cfg.actor.remote_retries):
            msg = self._ask_once(payload, obs.step)
            if msg is not None:
                self.timer.action_time(time.monotonic() - start)
                return msg
            self.timeouts += 1
        self.fallbacks += 1
        return None


def run_remote(args: argparse.Namespace, cfg: Config) -> int:
    procs.lower_priority(cfg.actor.nice, cfg.actor.idle_priority)
    run_name = cfg.net.run
    actor_id = args.id or process_id("actor")
    seed = args.seed if args.seed is not None else cfg.actor.seed + 1000 * (args.index + 1)
    num_actors = max(args.num_actors, args.index + 1)
    runtime = Runtime(cfg, "actor", actor_id)
    env = DoomEnv(cfg.env, seed=seed)
    runtime.close_if_never_open(env.close)  # its engine, should the wait for a router end it
    rng = np.random.default_rng(seed)
    env_steps = episodes = 0
    with runtime:
        session = runtime.session
        presence = runtime.announce()
        episode_pub = json_publisher(session, keys.episode(run_name, actor_id), block=True)
        policy = RemotePolicy(session, cfg, actor_id, args.remote_transport, seed)
        pace = runtime.follow_pace(policy.rejects, actor_id)
        log.info("%s: remote inference over %s", actor_id, args.remote_transport)
        obs, _ = env.reset()
        step, reset, reward, terminated, truncated = 0, True, 0.0, False, False
        mode: schema.Mode = "eval" if args.eval or rng.random() < cfg.actor.eval_share else "train"
        versions: list[int] = []
        rate_t, rate_steps, steps_per_s = time.monotonic(), 0, 0.0

        def beat() -> None:
            presence.beat(
                env_steps=env_steps,
                steps_per_s=steps_per_s,
                episodes=episodes,
                policy_version=max(versions, default=0),
                rejected_messages=policy.rejects.total,
                held=pace.held,
            )

        try:
            while not runtime.stop.is_set():
                if pace.hold():  # the learner is behind its replay ratio: no step, still alive
                    if (now := time.monotonic()) - rate_t >= 1.0:
                        steps_per_s = (env_steps - rate_steps) / (now - rate_t)
                        rate_t, rate_steps = now, env_steps
                    beat()
                    continue
                msg = codec.ObsMsg(
                    actor_id, args.index, num_actors, step, obs, reset, reward, terminated, truncated, mode
                )
                step += 1
                answer = policy.act(msg)
                if terminated or truncated:  # the end was reported: start the next episode
                    obs, _ = env.reset()
                    reset, reward, terminated, truncated = True, 0.0, False, False
                    mode = "eval" if args.eval or rng.random() < cfg.actor.eval_share else "train"
                    versions = []
                    continue
                if answer is None:
                    action, temperature = int(rng.integers(env.num_actions)), 1.0
                else:
                    action, temperature = answer.action, answer.temperature
                    versions.append(answer.policy_version)
                obs, reward, terminated, truncated, info = env.step(action)
                reset = False
                env_steps += 1
                policy.timer.stepped()
                if terminated or truncated:
                    episodes += 1
                    record = schema.EpisodeRecord(
                        actor=actor_id,
                        episode=episodes,
                        success=bool(info["success"]),
                        steps=int(info["steps"]),
                        tics=int(info["tics"]),
                        score=float(info["score"]),
                        policy_version=min(versions) if versions else 0,
                        mode=mode,
                        noise_sigma=float(env.noise_sigma),
                        aborted=bool(info["aborted"]),
                        temperature=0.0 if mode == "eval" else temperature,
                        kills=int(info["kills"]),
                        health=float(info["health"]),
                        scenario=cfg.env.scenario,
                    )
                    episode_pub.put(codec.encode_episode(record))
                now = time.monotonic()
                if now - rate_t >= 1.0:
                    steps_per_s = (env_steps - rate_steps) / (now - rate_t)
                    rate_t, rate_steps = now, env_steps
                beat()
                if args.max_env_steps is not None and env_steps >= args.max_env_steps:
                    break
        finally:
            presence.close()
            env.close()
    report = policy.timer.report()
    log.info(
        "%s: stopped after %d steps, %d episodes; round trip median %.2f ms, p99 %.2f ms; "
        "%d timeouts, %d random fallbacks",
        actor_id,
        env_steps,
        episodes,
        report["latency_ms"]["p50"],
        report["latency_ms"]["p99"],
        policy.timeouts,
        policy.fallbacks,
    )
    if args.json:
        policy.timer.write(
            args.json,
            actor=actor_id,
            inference=f"remote-{args.remote_transport}",
            envs=1,
            timeouts=policy.timeouts,
            fallbacks=policy.fallbacks,
        )
    return 0
