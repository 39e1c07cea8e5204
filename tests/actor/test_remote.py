"""Remote-inference mode: thin actors without torch, one batched inference service, over real Zenoh."""

from __future__ import annotations

import json
import re
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from processes import Collector, Procs, wait_for, wait_port

from common.agent.inference import InferenceCore
from common.config import NetConfig, load_config
from common.wire import codec, keys
from services import bus

RUN = "remote"
FRAME = np.zeros((85, 85), np.uint8)


def obs(actor: str, step: int, **kw) -> codec.ObsMsg:
    base = dict(
        actor=actor,
        index=0,
        num_actors=1,
        step=step,
        obs=FRAME,
        reset=False,
        reward=0.0,
        terminated=False,
        truncated=False,
        mode="train",
    )
    return codec.ObsMsg(**{**base, **kw})


# ------------------------------------------------------------------------------------------ the codec


def test_step_messages_round_trip_and_refuse_garbage() -> None:
    m = obs("a-1", 7, reset=True, mode="eval", obs=np.arange(85 * 85, dtype=np.uint8).reshape(85, 85) % 251)
    back = codec.decode_obs(codec.encode_obs(m), 85)
    assert back.actor == "a-1" and back.step == 7 and back.reset and back.mode == "eval"
    np.testing.assert_array_equal(back.obs, m.obs)
    a = codec.decode_action(codec.encode_action(codec.ActionMsg("a-1", 7, 2, 5, 0.3)))
    assert (a.action, a.policy_version) == (2, 5)
    for bad in (b"", b"\x00" * 10, codec.encode_obs(m)[:-5], codec.encode_action(a)):
        with pytest.raises(codec.WireError):
            codec.decode_obs(bad, 85)
    with pytest.raises(codec.WireError, match="expected uint8"):
        codec.decode_obs(codec.encode_obs(m), 84)
    with pytest.raises(codec.WireError, match="outside"):
        codec.decode_action(codec.encode_action(codec.ActionMsg("a-1", 7, 3, 5, 0.3)))


# ------------------------------------------------------------------------------------ the core, pure


def core(**overrides) -> InferenceCore:
    cfg = load_config(
        overrides={"replay.seq_len": 4, "replay.burn_in": 1, "model.name": "gru", **overrides}, environ={}
    )
    return InferenceCore(cfg, seed=0)


def test_core_builds_the_sequences_a_local_actor_would() -> None:
    c = core()
    replies, seqs = c.handle([obs("a", 0, reset=True)])
    assert len(replies) == 1 and not seqs
    for step in range(1, 4):
        replies, seqs = c.handle([obs("a", step, reward=0.5)])
    assert not seqs  # 3 transitions so far: the window of 4 is not full
    _, seqs = c.handle([obs("a", 4, reward=1.0, terminated=True)])
    (seq,) = seqs["a"]
    assert seq.first and seq.mask.all() and seq.terminated[-1]
    assert seq.rewards.tolist() == [0.5, 0.5, 0.5, 1.0]
    seq.validate(4, 85, c.model.state_size)
    assert c.env_steps == 4


def test_core_batches_actors_and_keeps_their_states_apart() -> None:
    c = core()
    rng = np.random.default_rng(0)
    frames = {a: rng.integers(0, 256, (85, 85), dtype=np.uint8) for a in ("a", "b")}
    c.handle([obs(a, 0, reset=True, obs=frames[a]) for a in ("a", "b")])
    state_a = c.slots["a"].state.clone()
    assert not torch.allclose(state_a, c.slots["b"].state)
    # the same request again (a retry) gets the cached answer and leaves the state alone
    replies, _ = c.handle([obs("a", 0, reset=True, obs=frames["a"])])
    assert c.duplicates == 1 and torch.equal(c.slots["a"].state, state_a) and replies[0].step == 0


def test_core_met_mid_episode_restarts_the_state_with_a_flag() -> None:
    c = core()
    c.handle([obs("x", 40)])  # a restarted service meets an actor in mid-episode
    assert c.restarted_states == 1
    for step in range(41, 46):
        _, seqs = c.handle([obs("x", step, terminated=step == 45)])
    assert not seqs["x"][0].first  # its zero state is not exact: burn-in is not trained


def test_greedy_for_eval_requests() -> None:
    c = core()
    c.handle([obs("e", 0, reset=True, mode="eval")])
    with torch.no_grad():
        q, _ = c.model(torch.from_numpy(FRAME[None, None]), c.slots["e"].state[None])
    reply, _ = c.handle([obs("e", 1, mode="eval")])
    assert reply[0].temperature == 0.0 and reply[0].action == int(q[0, 0].argmax())


# ------------------------------------------------------------------------------ real processes, Zenoh

NO_TORCH = (  # the thin actor through the `ncpdoom` CLI, in an interpreter where torch cannot import
    "import sys; sys.modules['torch'] = None; sys.modules['ncps'] = None; "
    "from services.cli import main; sys.exit(main(['actor', *sys.argv[1:]]))"
)
CHEAP = [
    "--set",
    "env.timeout_tics=120",
    "--set",
    "replay.seq_len=6",
    "--set",
    "replay.burn_in=2",
    "--set",
    "actor.send_sequences=2",
    "--set",
    f"net.run={RUN}",
    "--set",
    "actor.remote_timeout_s=0.3",
    "--set",
    "actor.remote_retries=1",
    "--set",
    "infer.report_every_s=2",
    "--set",
    "monitor.period_s=0.5",
    "--set",
    "monitor.print_period_s=0",
]


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["pubsub", "query"])
def test_thin_actors_without_torch_play_through_a_restarted_inference_service(
    tmp_path: Path, transport: str
) -> None:
    endpoint = bus.free_tcp_endpoint()
    procs = Procs(tmp_path / "logs")
    net = ["--connect", endpoint]
    try:
        procs.start("router", "-m", "services.router", "--listen", endpoint)
        wait_port(endpoint)
        procs.start("monitor", "-m", "services.monitor", *net, *CHEAP, "--run-dir", str(tmp_path / "run"))
        procs.start("infer", "-m", "services.infer", *net, *CHEAP)
        for i in range(2):
            procs.start(
                f"actor-{i}",
                "-c",
                NO_TORCH,
                *net,
                *CHEAP,
                "--id",
                f"thin-{i}",
                "--index",
                str(i),
                "--num-actors",
                "2",
                "--inference",
                "remote",
                "--remote-transport",
                transport,
                "--set",
                "actor.nice=0",
            )
        with bus.open_session(NetConfig(run=RUN, connect=[endpoint])) as session:
            episodes = Collector(codec.decode_episode)
            experience = Collector(
                lambda b: codec.decode_experience(b, seq_len=6, frame_size=85, state_size=23)
            )
            subs = [
                session.declare_subscriber(keys.episode_all(RUN), episodes),
                session.declare_subscriber(keys.experience_all(RUN), experience),
            ]
            wait_for(
                lambda: {e.actor for e in episodes.values()} >= {"thin-0", "thin-1"},
                "episodes from both thin actors",
                90,
                procs.logs,
            )
            wait_for(lambda: experience.values(), "sequences built by the inference service", 30, procs.logs)
            assert not episodes.errors and not experience.errors

            wait_for(lambda: "max batch" in procs.log("infer"), "a batch report", 30, procs.logs)
            procs.stop("infer", sig=signal.SIGKILL)  # mid-episode: actors time out, fall back, go on
            before, sequences = len(episodes.values()), len(experience.values())
            procs.start("infer", "-m", "services.infer", *net, *CHEAP)
            wait_for(
                lambda: len(experience.values()) >= sequences + 4,
                "sequences after the restart",
                90,
                procs.logs,
            )
            wait_for(
                lambda: len(episodes.values()) >= before + 4, "episodes after the restart", 90, procs.logs
            )
            for s in subs:
                s.undeclare()

        summary = wait_for(lambda: _summary(tmp_path / "run"), "summary.json", 20, procs.logs)
        assert summary["train"]["episodes"] + summary["eval"]["episodes"] >= 4
        assert summary["actors_alive"] == 2
        for i in range(2):
            assert procs.procs[f"actor-{i}"].poll() is None, procs.log(f"actor-{i}")
    finally:
        procs.stop_all()
    infer_log = procs.log("infer")
    sizes = [int(m) for m in re.findall(r"max batch (\d+)", infer_log)]
    assert sizes and max(sizes) >= 2, infer_log  # it batched both actors at least once
    restarted = [int(m) for m in re.findall(r"(\d+) states restarted", infer_log)]
    assert restarted and restarted[-1] >= 1, infer_log  # the new service met actors mid-episode
    thin = procs.log("actor-0")
    assert f"remote inference over {transport}" in thin and "Traceback" not in thin


def _summary(run_dir: Path) -> dict | None:
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return s if s["train"]["episodes"] + s["eval"]["episodes"] >= 4 else None
