"""Acting: several environments stepped together with one batched forward pass.

:class:`VectorActor` carries each environment's recurrent state, picks actions (Boltzmann for
training episodes, greedy for evaluation episodes), cuts experience into replay sequences and reports
finished episodes. It is the core of both the distributed actor process and the serial trainer.

One :class:`SequenceBuilder` per environment cuts its steps into sequences (the inference service uses it
too, for remote actors). Windows of ``T = seq_len`` steps start every ``T - burn_in`` steps, so
consecutive windows of one episode overlap by ``burn_in`` steps: the overlap warms up the recurrent state
of the next window and every step outside the first window's burn-in is trained exactly once. Each window
stores the acting network's state before its first observation (R2D2's "stored state"). At the episode
end the open window is emitted padded (mask False) unless every step in it was already emitted by the
previous window.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import Any, NamedTuple

import numpy as np
import torch

from common.agent.exploration import actor_temperatures, boltzmann
from common.agent.models import RecurrentQNet, build_model
from common.agent.weights_gate import GatedModel, WeightsGate
from common.config import Config
from common.env.doom import DoomEnv
from common.sequences import Sequence
from common.wire.schema import EpisodeRecord, Mode

# Up to this many environments per batched forward, act() runs torch's native CPU kernels (oneDNN off):
# at small batches oneDNN's per-call set-up costs more than its kernels save, at large ones less.
SMALL_BATCH = 8


class EnvStep(NamedTuple):
    """One env's step, and what :class:`VectorActor` needs of the episode it ended."""

    obs: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]
    noise_sigma: float  # the sigma of the episode this step belongs to (a reset draws the next one's)
    first_obs: np.ndarray | None  # the next episode's first frame, if this step ended the episode


def _step_and_reset(env: DoomEnv, action: int) -> EnvStep:
    """One env step and, if that ended the episode, the reset to the next one."""
    obs, reward, terminated, truncated, info = env.step(action)
    sigma = float(env.noise_sigma)
    first = env.reset()[0] if terminated or truncated else None
    return EnvStep(obs, reward, terminated, truncated, info, sigma, first)


class EnvStepper:
    """Steps several environments at once: the first on the calling thread, the rest on worker threads.

    ViZDoom's ``make_action`` and ``new_episode`` release the GIL while the engine process works, so
    the engines run in parallel and the wait on each engine overlaps the others' (stepped in turn and
    threaded compared in docs/performance.md). Each env keeps
    its own engine and noise generator, so the results do not depend on the threads' order."""

    def __init__(self, envs: list[DoomEnv], parallel: bool = True) -> None:
        self.envs = envs
        workers = len(envs) - 1 if parallel else 0
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="env") if workers > 0 else None

    def step(self, actions: list[int]) -> list[EnvStep]:
        """Step env i with ``actions[i]``; results in env order. An env's error is raised here."""
        if self._pool is None:
            return [_step_and_reset(env, a) for env, a in zip(self.envs, actions)]
        futures: list[Future[EnvStep]] = [
            self._pool.submit(_step_and_reset, env, a) for env, a in zip(self.envs[1:], actions[1:])
        ]
        try:
            first = _step_and_reset(self.envs[0], actions[0])
        finally:
            wait(futures)  # every worker is done before anything else happens, even after an error here
        return [first, *(f.result() for f in futures)]  # a worker's error: the first in env order

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)


class VectorActor(GatedModel):
    """``cfg.actor.envs`` environments, one model in eval mode, batched inference on the CPU."""

    model: RecurrentQNet

    def __init__(
        self,
        cfg: Config,
        actor_id: str = "actor-0",
        actor_index: int = 0,
        num_actors: int = 1,
        seed: int = 0,
        model: RecurrentQNet | None = None,
        eval_only: bool = False,
    ) -> None:
        self.cfg = cfg
        self.actor_id = actor_id
        self.eval_only = eval_only
        self.model = (model or build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions)).eval()
        self.policy_version = 0
        self.weights_gate = WeightsGate.from_config(cfg.actor)
        self.schedule = actor_temperatures(cfg.explore, actor_index, num_actors)
        self.rng = np.random.default_rng(seed)
        n = cfg.actor.envs
        self.envs = [DoomEnv(cfg.env, seed=seed * 1000 + i) for i in range(n)]
        self.builders = [SequenceBuilder(cfg.replay.seq_len, cfg.replay.burn_in) for _ in range(n)]
        self.state = self.model.initial_state(n)
        self._state_np = self.state.numpy()  # shares the tensor's memory: updated in place by act()
        self.obs = np.zeros((n, cfg.env.frame_size, cfg.env.frame_size), dtype=np.uint8)
        self.modes: list[Mode] = ["train"] * n
        self._any_eval = False  # some environment plays an evaluation episode (greedy)
        self.env_steps = 0  # steps taken by this actor, all environments
        self.train_steps = 0  # steps of training episodes: the temperature schedule's clock
        self.episodes = 0
        self.last_q: np.ndarray | None = None  # [n, actions] Q-values of the last act() (for previews)
        self.last_actions: np.ndarray | None = None  # [n] the actions it chose
        self.act_seconds: float = 0.0  # how long the last act() took (the batched forward pass)
        self.stepper = EnvStepper(self.envs, parallel=cfg.actor.parallel_envs)
        for i in range(n):
            self._begin_episode(i, self.envs[i].reset()[0])

    # -- stepping -------------------------------------------------------------------------------

    def _begin_episode(self, i: int, obs: np.ndarray) -> None:
        """Env i has been reset and shows ``obs``: a fresh recurrent state, a mode, a sequence builder."""
        self.obs[i] = obs
        self._state_np[i] = 0.0
        if self.eval_only:
            self.modes[i] = "eval"
        else:
            self.modes[i] = "eval" if self.rng.random() < self.cfg.actor.eval_share else "train"
        self._any_eval = "eval" in self.modes
        self.builders[i].reset(obs, self._state_np[i])

    @property
    def temperature(self) -> float:
        return self.schedule(self.train_steps)

    def act(self) -> np.ndarray:
        """Choose one action per environment and advance the recurrent states."""
        start = time.perf_counter()
        # inference_mode (no autograd bookkeeping at all) and, up to SMALL_BATCH, torch's native CPU
        # kernels rather than oneDNN's, whose per-call set-up dominates at small batch; the values are
        # the same within float rounding.
        mkldnn = torch._C._get_mkldnn_enabled()  # what torch.backends.mkldnn.enabled reads and sets
        torch._C._set_mkldnn_enabled(mkldnn and len(self.envs) > SMALL_BATCH)
        try:
            with torch.inference_mode():
                q_t, state = self.model(torch.from_numpy(self.obs).unsqueeze(1), self.state)
                self.state.copy_(state)  # the state stays one plain tensor: _state_np views it
        finally:
            torch._C._set_mkldnn_enabled(mkldnn)
        q = q_t[:, 0].numpy()
        actions = boltzmann(q, self.temperature, self.rng)
        if self._any_eval:
            for i, mode in enumerate(self.modes):
                if mode == "eval":
                    actions[i] = int(np.argmax(q[i]))
        self.last_q, self.last_actions = q, actions
        self.act_seconds = time.perf_counter() - start
        return actions

    def step(self) -> tuple[list[Sequence], list[EpisodeRecord]]:
        """Step every environment once: (completed sequences, finished episodes)."""
        actions = self.act()
        sequences: list[Sequence] = []
        finished: list[EpisodeRecord] = []
        temperature = self.temperature
        state_np, version = self._state_np, self.policy_version
        action_list = actions.tolist()
        results = self.stepper.step(action_list)
        for i, (action, (obs, reward, terminated, truncated, info, sigma, first)) in enumerate(
            zip(action_list, results)
        ):
            self.env_steps += 1
            if self.modes[i] == "train":
                self.train_steps += 1
            if not info["aborted"]:
                new = self.builders[i].step(action, reward, terminated, truncated, obs, state_np[i], version)
                if new:
                    sequences += new
            self.obs[i] = obs
            if terminated or truncated:
                self.episodes += 1
                finished.append(
                    EpisodeRecord(
                        actor=self.actor_id,
                        episode=self.episodes,
                        success=bool(info["success"]),
                        steps=int(info["steps"]),
                        tics=int(info["tics"]),
                        score=float(info["score"]),
                        policy_version=self.policy_version,
                        mode=self.modes[i],
                        noise_sigma=sigma,
                        aborted=bool(info["aborted"]),
                        temperature=0.0 if self.modes[i] == "eval" else temperature,
                        time=time.time(),
                        kills=int(info["kills"]),
                        health=float(info["health"]),
                        scenario=self.cfg.env.scenario,
                    )
                )
                assert first is not None  # _step_and_reset resets every env whose episode ended
                self._begin_episode(i, first)
        return sequences, finished

    @property
    def engine_restarts(self) -> int:
        return sum(env.engine_restarts for env in self.envs)

    def close(self) -> None:
        self.stepper.close()
        for env in self.envs:
            env.close()


class SequenceBuilder:
    """Actor-side builder for one environment.

    Usage: ``reset(obs0, state0)`` at the episode start, then for each step
    ``step(action, reward, terminated, truncated, next_obs, next_state, policy_version)`` where
    ``next_state`` is the network's state after it read the current observation, i.e. the state
    before ``next_obs``. ``policy_version`` is the version of the policy that chose ``action``; a
    sequence records the lowest version among its steps (the oldest policy that acted in it, so
    policy lag is never under-reported).

    Holds only the open window (at most ``T + 1`` frames), never a whole episode.
    """

    def __init__(self, seq_len: int, burn_in: int) -> None:
        if seq_len < 1:
            raise ValueError(f"seq_len must be >= 1, got {seq_len}")
        if not 0 <= burn_in < seq_len:
            raise ValueError(f"burn_in must be in [0, seq_len={seq_len}), got {burn_in}")
        self.seq_len = seq_len
        self.burn_in = burn_in
        self.stride = seq_len - burn_in
        self._obs: list[np.ndarray] = []  # frames of the open window: obs[start .. start + len(actions)]
        self._states: list[np.ndarray] = []  # the state before each of those frames
        self._actions: list[int] = []
        self._rewards: list[float] = []
        self._terminated: list[bool] = []
        self._truncated: list[bool] = []
        self._versions: list[int] = []
        self._first = True  # the open window starts at the episode start
        self._emitted = 0  # leading steps of the open window already emitted by the previous window
        self._active = False

    @property
    def active(self) -> bool:
        """An episode is in progress (reset was called and it has not ended)."""
        return self._active

    def reset(self, obs0: np.ndarray, state0: np.ndarray, first: bool = True) -> None:
        """Start an episode; any unfinished one is dropped (e.g. after an engine crash).

        ``first=False`` starts recording mid-episode (e.g. an inference service that restarted and
        lost the state): the zero state is then not exact, so the burn-in steps are not trained.
        """
        self._clear()
        self._obs.append(np.array(obs0, dtype=np.uint8, copy=True))
        self._states.append(np.array(state0, dtype=np.float32, copy=True).reshape(-1))
        self._first = first
        self._emitted = 0
        self._active = True

    def step(
        self,
        action: int,
        reward: float,
        terminated: bool,
        truncated: bool,
        next_obs: np.ndarray,
        next_state: np.ndarray,
        policy_version: int = 0,
    ) -> list[Sequence]:
        """Record one step; return the sequences it completes (zero, one, or one at the episode end).

        When both ``terminated`` and ``truncated`` are set (gymnasium's ViZDoom wrapper does so on a
        timeout, with an all-zero final frame) the step counts as terminated: nothing is bootstrapped
        from a frame that may not be a real observation.
        """
        if not self._active:
            raise RuntimeError("SequenceBuilder.step called before reset (or after the episode ended)")
        terminated = bool(terminated)
        truncated = bool(truncated) and not terminated
        self._actions.append(int(action))
        self._rewards.append(float(reward))
        self._terminated.append(terminated)
        self._truncated.append(truncated)
        self._versions.append(int(policy_version))
        self._obs.append(np.array(next_obs, dtype=np.uint8, copy=True))
        self._states.append(np.array(next_state, dtype=np.float32, copy=True).reshape(-1))

        out: list[Sequence] = []
        if terminated or truncated:
            if len(self._actions) > self._emitted:
                out.append(self._emit())
            self._clear()
            self._active = False
        elif len(self._actions) == self.seq_len:
            out.append(self._emit())
            self._advance()
        return out

    def _emit(self) -> Sequence:
        t, n = self.seq_len, len(self._actions)
        pad = t - n
        obs = np.stack(self._obs + [self._obs[-1]] * pad)
        mask = np.zeros(t, dtype=bool)
        mask[:n] = True
        return Sequence(
            obs=obs,
            actions=np.array(self._actions + [0] * pad, dtype=np.uint8),
            rewards=np.array(self._rewards + [0.0] * pad, dtype=np.float32),
            terminated=np.array(self._terminated + [False] * pad, dtype=bool),
            truncated=np.array(self._truncated + [False] * pad, dtype=bool),
            mask=mask,
            state=self._states[0].copy(),
            first=self._first,
            policy_version=min(self._versions),
        )

    def _advance(self) -> None:
        """Slide the window by the stride, keeping the last ``burn_in`` steps as the next overlap."""
        s = self.stride
        del self._obs[:s], self._states[:s], self._actions[:s], self._rewards[:s]
        del self._terminated[:s], self._truncated[:s], self._versions[:s]
        self._first = False
        self._emitted = self.burn_in

    def _clear(self) -> None:
        for buf in (
            self._obs,
            self._states,
            self._actions,
            self._rewards,
            self._terminated,
            self._truncated,
            self._versions,
        ):
            buf.clear()
