"""Central inference for remote actors: one model, every actor's recurrent state, batched steps.

The remote-inference mode's AI side, without any transport: :meth:`InferenceCore.handle` takes the
per-step messages that arrived together, records each actor's last transition into its
:class:`~common.agent.acting.SequenceBuilder` (so the learner gets exactly the sequences a local actor
would have built), runs one batched forward pass and returns one action per message.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from common.agent.acting import SequenceBuilder
from common.agent.exploration import TemperatureSchedule, actor_temperatures, boltzmann
from common.agent.models import RecurrentQNet, model_for
from common.agent.weights_gate import GatedModel, WeightsGate
from common.config import Config
from common.sequences import Sequence
from common.wire.codec import ActionMsg, ObsMsg


@dataclass
class ActorSlot:
    state: torch.Tensor  # [S], the state before the next observation
    builder: SequenceBuilder
    schedule: TemperatureSchedule
    last_step: int = -1
    last_reply: ActionMsg | None = None
    last_action: int | None = None  # None: no open episode (after an end, or never seen)
    train_steps: int = 0
    last_seen: float = field(default_factory=time.monotonic)


class InferenceCore(GatedModel):
    model: RecurrentQNet

    def __init__(
        self,
        cfg: Config,
        model: RecurrentQNet | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        # The model runs on ``device``; every actor's recurrent state stays on the CPU (its sequences need
        # it there), so a batch moves there and back once per forward pass.
        self.model = (model or model_for(cfg)).eval().to(self.device)
        self.policy_version = 0
        self.weights_gate = WeightsGate.from_config(cfg.actor)
        self.rng = np.random.default_rng(seed)
        self.slots: dict[str, ActorSlot] = {}
        self.env_steps = 0
        self.restarted_states = 0  # actors met mid-episode (e.g. after this service restarted)
        self.duplicates = 0  # repeated requests answered from the cache

    def _slot(self, m: ObsMsg) -> ActorSlot:
        slot = self.slots.get(m.actor)
        if slot is None:
            slot = ActorSlot(
                state=self.model.initial_state(1)[0].cpu(),
                builder=SequenceBuilder(self.cfg.replay.seq_len, self.cfg.replay.burn_in),
                schedule=actor_temperatures(self.cfg.explore, m.index, m.num_actors),
            )
            self.slots[m.actor] = slot
        slot.last_seen = time.monotonic()
        return slot

    def _record(self, m: ObsMsg, slot: ActorSlot) -> list[Sequence]:
        """Fold the transition that led to ``m.obs`` into the actor's builder."""
        if m.reset:
            slot.state.zero_()
            slot.builder.reset(m.obs, slot.state.numpy())
            return []
        if slot.last_action is None or not slot.builder.active:
            # Met mid-episode: start recording from here, with a state that is not exact.
            self.restarted_states += 1
            slot.state.zero_()
            slot.builder.reset(m.obs, slot.state.numpy(), first=False)
            return []
        self.env_steps += 1
        if m.mode == "train":
            slot.train_steps += 1
        return slot.builder.step(
            slot.last_action,
            m.reward,
            m.terminated,
            m.truncated,
            m.obs,
            slot.state.numpy(),
            self.policy_version,
        )

    @torch.no_grad()
    def handle(self, msgs: list[ObsMsg]) -> tuple[list[ActionMsg], dict[str, list[Sequence]]]:
        """One reply per message (same order) and the sequences completed, by actor."""
        replies: list[ActionMsg | None] = [None] * len(msgs)
        sequences: dict[str, list[Sequence]] = {}
        todo: list[tuple[int, ObsMsg, ActorSlot]] = []
        for i, m in enumerate(msgs):
            slot = self._slot(m)
            if m.step <= slot.last_step and slot.last_reply is not None:
                self.duplicates += 1  # a retried request: same answer, state untouched
                replies[i] = slot.last_reply
                continue
            slot.last_step = m.step
            done = self._record(m, slot)
            if done:
                sequences.setdefault(m.actor, []).extend(done)
            if m.terminated or m.truncated:
                slot.last_action = None
                replies[i] = slot.last_reply = ActionMsg(m.actor, m.step, 0, self.policy_version, 0.0)
                continue
            todo.append((i, m, slot))
        if todo:
            obs = torch.from_numpy(np.stack([m.obs for _, m, _ in todo])).unsqueeze(1).to(self.device)
            state = torch.stack([s.state for _, _, s in todo]).to(self.device)
            q, new_state = self.model(obs, state)
            q, new_state = q[:, 0].cpu().numpy(), new_state.cpu()
            temps = np.array([s.schedule(s.train_steps) for _, _, s in todo])
            actions = boltzmann(q, temps, self.rng)
            for j, (i, m, slot) in enumerate(todo):
                greedy = m.mode == "eval"
                a = int(np.argmax(q[j])) if greedy else int(actions[j])
                slot.state = new_state[j].clone()
                slot.last_action = a
                replies[i] = slot.last_reply = ActionMsg(
                    m.actor, m.step, a, self.policy_version, 0.0 if greedy else float(temps[j])
                )
        return [r for r in replies if r is not None], sequences

    def active_actors(self, within_s: float) -> set[str]:
        """Actors heard from in the last ``within_s`` seconds."""
        now = time.monotonic()
        return {a for a, s in self.slots.items() if now - s.last_seen < within_s}

    def evict_idle(self, max_idle_s: float) -> list[str]:
        now = time.monotonic()
        gone = [a for a, s in self.slots.items() if now - s.last_seen > max_idle_s]
        for a in gone:
            del self.slots[a]
        return gone
