"""One typed configuration shared by every service.

Sources, lowest priority first: the defaults below, a TOML file, environment variables
(``NCPDOOM__SECTION__FIELD=value``, e.g. ``NCPDOOM__LEARN__LR=3e-4``) and explicit overrides
(``section.field=value`` strings, which the command line produces). The result is validated once;
a bad value raises :class:`ConfigError` naming the field, the value and what was expected.
"""

from __future__ import annotations

import copy
import json
import os
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationError,
    field_validator,
    model_validator,
)

from common import scenarios

ENV_PREFIX = "NCPDOOM__"
_NO_PASSWORD_HERE = (
    "net.password is taken only from the environment (NCPDOOM__NET__PASSWORD); "
    "or point net.password_file at a file outside the repository"
)

ModelName = Literal["ncp", "cfc", "lstm", "gru", "rnn", "rowwise"]
MODEL_NAMES: tuple[str, ...] = ("ncp", "cfc", "lstm", "gru", "rnn", "rowwise")


class ConfigError(ValueError):
    """A configuration value is missing, malformed or out of range."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class EnvConfig(_Section):
    """The ViZDoom scenario and its preprocessing."""

    scenario: str = Field(
        "basic",
        validate_default=True,  # the default's .cfg is read (and checked) too
        description="ViZDoom scenario (`ncpdoom scenarios` lists them): its .cfg gives the actions and the "
        "episode limit; its settings in common/scenarios.py are a config layer above the defaults.",
    )
    frame_skip: int = Field(4, ge=1, le=32, description="Game tics per agent action (the paper: 1).")
    resolution: Literal["160x120", "320x240", "640x480"] = Field(
        "160x120", description="Engine render resolution, before the 85x85 resize."
    )
    frame_size: int = Field(85, ge=16, le=256, description="Side of the square preprocessed frame.")
    reward: Literal["success", "native"] = Field(
        "native",
        description="'success': 1 on the step that kills the monster, else 0 (the paper; on a goal or "
        "survive scenario, 1 on the step that ends the episode a success). "
        "'native': the game's own score change times reward_scale.",
    )
    reward_scale: float = Field(0.01, gt=0, description="Multiplier for the native reward.")
    health_reward: float = Field(
        0.0,
        ge=0,
        description="Reward shaping: added reward per point of HEALTH gained in a step (a lost point costs "
        "as much). Training only; the score and success stay the game's (health_gathering uses it).",
    )
    ammo_reward: float = Field(
        0.0,
        ge=0,
        description="Reward shaping: added reward per round of the selected weapon's ammo gained in a step "
        "(a round fired costs as much). Training only; the score and success stay the game's "
        "(defend_the_center uses it: without a price on a round an agent fires them all; "
        "docs/results/scenarios/README.md).",
    )
    novelty_reward: float = Field(
        0.0,
        ge=0,
        description="Reward shaping for exploration: added reward for each step that enters a square of "
        "novelty_cell map units (from POSITION_X/Y) the player has not been in before in the episode. "
        "Training only; the score and success stay the game's. Off by default: it did not help my_way_home "
        "(docs/results/scenarios/README.md).",
    )
    novelty_cell: float = Field(
        64.0, gt=0, description="Side of novelty_reward's squares, in map units (the player is 32 wide)."
    )
    timeout_tics: int = Field(
        300,
        ge=1,
        description="Episode length limit in game tics; default: the scenario's .cfg limit (basic: 300), "
        "or its settings' cap where the .cfg sets none (take_cover, defend_the_line: 2100).",
    )
    noise_sigma: float = Field(
        0.0,
        ge=0,
        le=255,
        description="Std of Gaussian pixel noise on the raw 0-255 frame (paper: 50); see frame_source.",
    )
    frame_source: Literal["auto", "paper", "render"] = Field(
        "auto",
        description="The frame the noise goes on and the resize starts from. 'paper': the paper's State "
        "node, a 320x240 RGB24 render, noise per channel, then gray (BT.601). 'render': the engine's "
        "GRAY8 frame at `resolution` (the same sigma leaves more noise on the 85x85 input than the paper's "
        "state does; docs/performance.md). 'auto': 'paper' when noise is asked for, else 'render' (the "
        "full-size render only where noise needs it).",
    )
    noise_sigma_max: float = Field(
        0.0,
        ge=0,
        le=255,
        description="Training-time augmentation: when above noise_sigma, each episode draws its sigma "
        "uniformly from [noise_sigma, noise_sigma_max].",
    )
    max_restarts: int = Field(20, ge=0, description="Engine crashes survived per environment.")

    @field_validator("scenario")
    @classmethod
    def _known_scenario(cls, name: str) -> str:
        # ScenarioError (a ValueError): unknown (naming the known ones), missing from the ViZDoom
        # install, or with buttons that cannot be one-hot actions; read once per process (cached)
        scenarios.spec(name)
        return name

    @model_validator(mode="wrap")
    @classmethod
    def _scenario_limit(cls, data: Any, handler: Any) -> Any:
        """An unset timeout_tics is the scenario's own limit: its .cfg's, else its settings' cap (and
        stays unset: a copy made for another scenario gets that one's)."""
        filled = False
        if isinstance(data, dict) and data.get("timeout_tics") is None:
            name = data.get("scenario", "basic")
            try:
                limit = scenario_timeout_tics(name) if isinstance(name, str) else 0
            except scenarios.ScenarioError:
                limit = 0  # the field validator names the problem
            if limit:
                data, filled = {**data, "timeout_tics": limit}, True
        model = handler(data)
        if filled and isinstance(model, EnvConfig):
            model.__pydantic_fields_set__.discard("timeout_tics")
        return model

    @property
    def num_actions(self) -> int:
        """One one-hot action per button of the scenario's .cfg (basic: 3)."""
        return scenarios.spec(self.scenario).num_actions


def scenario_timeout_tics(name: str) -> int:
    """``name``'s episode limit: its .cfg's, else the ``env.timeout_tics`` of its settings (0: none)."""
    limit = scenarios.spec(name).episode_timeout_tics
    if limit:
        return limit
    cap = scenarios.get(name).settings.get("env.timeout_tics", 0)
    return int(cap) if isinstance(cap, int | float | str) else 0


class ModelConfig(_Section):
    """The CNN + recurrent Q-network."""

    name: ModelName = Field("ncp", description="Recurrent head: ncp, cfc, lstm, gru, rnn or rowwise.")
    inter_neurons: int = Field(12, ge=1)
    command_neurons: int = Field(8, ge=1)
    sensory_fanout: int = Field(4, ge=1)
    inter_fanout: int = Field(4, ge=1)
    recurrent_command_synapses: int = Field(6, ge=0)
    motor_fanin: int = Field(4, ge=1)
    wiring_seed: int = Field(22222, description="Seed of the NCP wiring (the paper's 22222).")
    ode_unfolds: int = Field(6, ge=1, description="LTC solver unfolds per step.")
    ltc_impl: Literal["fast", "ncps"] = Field(
        "fast",
        description="LTC of the ncp and rowwise heads: 'fast' (common/agent/ltc.py, fused solver) or 'ncps' "
        "(ncps.torch.LTC, the reference). Same parameters and state_dict: checkpoints load in either.",
    )
    ltc_constraint: Literal["softplus", "clip"] = Field(
        "softplus",
        description="How the LTC keeps w, sensory_w, cm and gleak non-negative: 'softplus' of the raw "
        "parameter in every forward (ncps's torch default) or 'clip' at 0 after every update (the paper's "
        "Keras NonNeg constraint; the same initial draws then mean different initial values).",
    )
    hidden_size: int | None = Field(
        None, ge=1, description="Units of the lstm/gru/rnn head; default: sized to match the ncp head."
    )


class ReplayConfig(_Section):
    """R2D2-style sequence replay."""

    capacity: int = Field(4000, ge=1, description="Sequences kept (memory: ~capacity * (T+1) * 7.2 KB).")
    seq_len: int = Field(10, ge=2, description="Steps per stored sequence, burn-in included.")
    burn_in: int = Field(2, ge=0, description="Leading steps used only to warm up the recurrent state.")
    prioritized: bool = Field(True, description="Prioritised sampling (R2D2 mix of max and mean |TD|).")
    priority_exponent: float = Field(0.6, ge=0)
    importance_exponent: float = Field(0.4, ge=0, le=1)
    priority_eta: float = Field(0.9, ge=0, le=1, description="Weight of max vs mean |TD| in a priority.")
    min_size: int = Field(64, ge=1, description="Sequences stored before learning starts.")
    save_on_stop: bool = Field(
        True,
        description="On a graceful stop the learner writes its replay beside its last checkpoint "
        "(RUN_DIR/checkpoints/replay.bin, the filled slots: up to capacity * ((seq_len+1) * frame_size^2 "
        "+ 8 * seq_len + 4 * state_size + 18) bytes) and its next start loads it; false: not written.",
    )

    @model_validator(mode="after")
    def _burn_in_shorter_than_sequence(self) -> ReplayConfig:
        if self.burn_in >= self.seq_len:
            raise ValueError(f"burn_in ({self.burn_in}) must be smaller than seq_len ({self.seq_len})")
        return self


class LearnConfig(_Section):
    """The double-DQN update on sequences."""

    batch_size: int = Field(16, ge=1, description="Sequences per update.")
    lr: float = Field(1e-3, gt=0, description="Adam learning rate (basic's settings: 2e-3).")
    adam_eps: float = Field(1e-5, gt=0)
    gamma: float = Field(0.97, gt=0, le=1, description="Discount per agent step.")
    n_step: int = Field(3, ge=1, description="n of the n-step return (1: one-step DQN).")
    double_dqn: bool = Field(True, description="Select the bootstrap action with the online network.")
    target_update: Literal["hard", "soft"] = Field("hard")
    target_period: int = Field(50, ge=1, description="Updates between hard target copies.")
    target_tau: float = Field(0.005, gt=0, le=1, description="Soft target update rate per update.")
    grad_clip: float = Field(10.0, gt=0, description="Max global gradient norm.")
    replay_ratio: float = Field(
        4.0,
        gt=0,
        description="Sequence-steps trained per environment step received: the learner trains at most "
        "this much, and (rate_limit) holds the actors back when it falls behind it. basic's settings "
        "(common/scenarios.py) set 6, chosen with the learning rate on training seeds (docs/performance.md).",
    )
    rate_limit: bool = Field(
        True,
        description="Replay-ratio limiter: the learner tells the actors to hold (ai/pace) while the env "
        "steps it received exceed what it trained at replay_ratio by pace_error_buffer (false: never).",
    )
    pace_error_buffer: float = Field(
        500.0,
        ge=0,
        description="Env steps the actors may run ahead of the learner's target before they hold; they run "
        "again below half of it (hysteresis).",
    )
    pace_period_s: float = Field(
        0.1, gt=0, le=5, description="Seconds between pace messages (also sent at once on a change)."
    )
    threads: int = Field(1, ge=1, description="torch threads for the learner.")
    device: str = Field(
        "auto", pattern=r"^(auto|cpu|cuda(:\d+)?)$", description="auto (CUDA if available), cpu or cuda[:N]."
    )
    seed: int = Field(0)
    publish_every: int = Field(10, ge=1, description="Updates between weight broadcasts to the actors.")
    republish_s: float = Field(
        2.0,
        gt=0,
        description="Seconds between weight broadcasts, trained or not (a new version of the same weights), "
        "while experience played by a version above the learner's is refused: an actor that took a forged "
        "version leaves it after a few rising versions below it, which a learner refusing all its "
        "experience would never train to publish.",
    )
    checkpoint_every_s: float = Field(60.0, gt=0, description="Seconds between checkpoints.")
    snapshot_every: int = Field(
        0,
        ge=0,
        description="Learner updates between snapshots: the weights after each multiple of this many "
        "updates, kept in RUN_DIR/snapshots/ckpt-<updates>.pt (checkpoint format, no replay, never "
        "pruned) for learning curves; 0: none.",
    )
    ingest_queue: int = Field(
        256, ge=1, description="Experience messages held between the network and replay; beyond: dropped."
    )
    ingest_queue_bytes: int | None = Field(
        None,
        ge=1,
        description="Bytes of experience held between the network and replay; beyond: the oldest dropped. "
        "Default (null): ingest_queue messages of actor.send_sequences sequences, and at least two of "
        "the largest message the learner accepts (common/wire/limits.py).",
    )
    max_policy_lag: int = Field(
        100,
        ge=0,
        description="Sequences played by weights more than this many versions behind the learner's are "
        "refused (counted as stale_sequences); 0: no limit.",
    )


class ExploreConfig(_Section):
    """Boltzmann exploration with a temperature schedule."""

    temperature_start: float = Field(1.0, gt=0, description="Softmax temperature on Q at step 0.")
    temperature_end: float = Field(0.05, gt=0, description="Temperature after decay_steps.")
    decay_steps: int = Field(10000, ge=1, description="Environment steps (per actor) of the decay.")
    actor_spread: float = Field(
        1.0, ge=0, description="Actor i of N uses end temperature * (1+spread)^(i/(N-1)): diverse actors."
    )


class ActorConfig(_Section):
    """An actor process."""

    envs: int = Field(
        8,
        ge=1,
        le=64,
        description="Environments stepped together with batched inference (8: the fastest measured to "
        "solve basic through `up`; docs/performance.md).",
    )
    parallel_envs: bool = Field(
        True,
        description="Step the environments on threads at once (the engines release the GIL); off: in turn.",
    )
    eval_share: float = Field(
        0.1, ge=0, le=1, description="Share of episodes played greedily and reported as evaluation."
    )
    threads: int = Field(1, ge=1, description="torch threads per actor.")
    seed: int = Field(0)
    nice: int = Field(
        0,
        ge=0,
        le=19,
        description="OS priority niceness of the actor process and its engines. `ncpdoom up`, where every "
        "process shares one machine, sets 19 (and idle_priority) unless either is set: the learner sets "
        "the pace. Elsewhere (containers, other hosts) the replay-ratio limiter alone keeps the actors to "
        "the learner's pace.",
    )
    idle_priority: bool = Field(
        False,
        description="Run the actor and its engines as Linux SCHED_IDLE tasks, which get a core only when "
        "no other process wants it (stronger than nice 19; ignored where the OS has no such policy). "
        "`ncpdoom up` sets it (and nice 19) unless either is set.",
    )
    pace_timeout_s: float = Field(
        3.0,
        gt=0,
        description="An actor told to hold runs free again when no pace message came for this long "
        "(the learner is gone or stuck).",
    )
    send_sequences: int = Field(4, ge=1, le=64, description="Sequences batched into one experience message.")
    send_interval_s: float = Field(0.25, gt=0, description="Longest wait before pending sequences are sent.")
    weights_timeout_s: float = Field(3.0, gt=0, description="How long to wait for the first weights query.")
    weights_max_rate: float = Field(
        1000.0,
        gt=0,
        description="Weights versions a second that no learner publishes faster than: within the learner "
        "epoch followed, a version further ahead of the last one applied than this rate allows since then "
        "(plus actor.weights_max_jump) is refused as forged and counted.",
    )
    weights_max_jump: int = Field(
        1000, ge=1, description="Versions ahead of the last one applied that are taken however soon after."
    )
    buffer_sequences: int = Field(
        512,
        ge=1,
        description="Sequences held while no learner is alive (about 80 KB each at the defaults); beyond: "
        "the oldest are dropped and counted. Sent when a learner is back.",
    )
    preview_hz: float = Field(
        0.0,
        ge=0,
        le=30,
        description="Frames a second sent to the dashboard on state/<actor>/preview (0: off, nothing sent).",
    )
    remote_timeout_s: float = Field(
        0.5, gt=0, description="Remote inference: how long an actor waits for its action before retrying."
    )
    remote_retries: int = Field(
        2, ge=0, description="Remote inference: retries of a late request before a random action (counted)."
    )


class InferConfig(_Section):
    """The central inference service of the remote-inference mode."""

    window_ms: float = Field(2.0, ge=0, description="How long to gather requests into one batch.")
    max_batch: int = Field(64, ge=1, description="Most observations in one forward pass.")
    threads: int = Field(1, ge=1, description="torch threads.")
    device: str = Field(
        "auto", pattern=r"^(auto|cpu|cuda(:\d+)?)$", description="auto (CUDA if available), cpu or cuda[:N]."
    )
    idle_evict_s: float = Field(120.0, gt=0, description="Forget an actor's state after this silence.")
    report_every_s: float = Field(10.0, gt=0, description="Seconds between batch-size reports in the log.")
    queue: int = Field(4096, ge=1, description="Observations (puts and queries) waiting for a batch.")
    queue_bytes: int | None = Field(
        None,
        ge=1,
        description="Bytes of observations waiting for a batch; beyond: the oldest dropped. Default "
        "(null): `queue` observations of this run's frame size (common/wire/limits.py).",
    )


class MonitorConfig(_Section):
    """The monitor process."""

    window: int = Field(100, ge=1, description="Episodes in each rolling window.")
    period_s: float = Field(1.0, gt=0, description="Seconds between published summaries.")
    stale_after_s: float = Field(
        10.0, gt=0, description="A process holding its liveliness token but silent this long counts as hung."
    )
    print_period_s: float = Field(5.0, ge=0, description="Seconds between terminal lines (0: none).")
    http_port: int = Field(
        8080, ge=0, le=65535, description="Port of the live dashboard, http://HOST:PORT/ (0: no dashboard)."
    )
    http_host: str = Field(
        "127.0.0.1",
        min_length=1,
        description="Address the dashboard listens on (0.0.0.0: every interface, e.g. inside a container).",
    )
    tensorboard: bool = Field(
        True, description="Write TensorBoard scalars to RUN_DIR/tb/monitor (when it has a run dir)."
    )
    inbox: int = Field(10_000, ge=1, description="Episodes, stats, heartbeats and tokens waiting to be read.")
    inbox_bytes: int = Field(
        16 * 2**20,
        ge=2**20,
        description="Bytes those may hold, each kind at most half; beyond: the newest dropped. 16 MiB: "
        "`inbox` messages of 1.6 KiB (a legitimate one is under 1 KiB) and 16 at the JSON decoders' 1 MiB "
        "limit.",
    )


class TlsConfig(_Section):
    """TLS for ``tls/`` endpoints (Zenoh's transport/link/tls): the certificates are PEM files."""

    root_ca_certificate: str | None = Field(
        None,
        min_length=1,
        description="CA certificate a client checks its router's certificate against (and, with mtls, a "
        "router its clients'); unset: the system's public CAs (webpki roots).",
    )
    certificate: str | None = Field(
        None,
        min_length=1,
        description="This process's own certificate chain: a router's on its tls/ listeners, a client's "
        "only with mtls.",
    )
    private_key: str | None = Field(
        None, min_length=1, description="The private key of tls.certificate (keep it 0600)."
    )
    mtls: bool = Field(
        False, description="Mutual TLS: a router asks every client for a certificate signed by its CA."
    )

    @model_validator(mode="after")
    def _pair(self) -> TlsConfig:
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("net.tls.certificate and net.tls.private_key go together")
        return self


class NetConfig(_Section):
    """Where the Zenoh session connects."""

    run: str = Field("default", pattern=r"^[A-Za-z0-9_\-]+$", description="Run name: the key prefix.")
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = Field(default_factory=list)
    connect_timeout_s: float = Field(
        30.0, description="How long opening a session waits for a router to answer (negative: forever)."
    )
    connect_log_every_s: float = Field(
        10.0, gt=0, description="While a session waits for its router: a log line this often, saying so."
    )
    heartbeat_period_s: float = Field(1.0, gt=0, description="Seconds between application heartbeats.")
    tls: TlsConfig = Field(default_factory=TlsConfig)
    user: str | None = Field(
        None,
        pattern=r"^[A-Za-z0-9_.\-]{1,64}$",
        description="Zenoh user name (transport/auth/usrpwd) for a router with authentication, e.g. 'actor'.",
    )
    password_file: str | None = Field(
        None, min_length=1, description="File holding net.user's password (one line; keep it 0600)."
    )
    # Only from the environment (NCPDOOM__NET__PASSWORD): load_config refuses it in a file or an override,
    # and it is never dumped (exclude), so a saved config.json or up-config.json never holds it.
    password: SecretStr | None = Field(None, exclude=True, repr=False)

    @model_validator(mode="after")
    def _credentials_complete(self) -> NetConfig:
        has_secret = self.password is not None or self.password_file is not None
        if self.user is None and has_secret:
            raise ValueError("a password (net.password_file or NCPDOOM__NET__PASSWORD) needs net.user")
        if self.user is not None and not has_secret:
            raise ValueError(f"net.user {self.user!r} needs net.password_file or NCPDOOM__NET__PASSWORD")
        if self.password is not None and self.password_file is not None:
            raise ValueError("give net.password_file or NCPDOOM__NET__PASSWORD, not both")
        return self

    def credentials(self) -> tuple[str, str] | None:
        """(user, password) for transport/auth/usrpwd, or None; ConfigError if the file is unusable."""
        if self.user is None:
            return None
        if self.password is not None:
            source = "NCPDOOM__NET__PASSWORD"
            secret = self.password.get_secret_value()
        else:
            source = f"net.password_file {self.password_file}"
            try:
                secret = Path(str(self.password_file)).read_text().strip("\r\n")
            except (OSError, UnicodeDecodeError) as exc:
                why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
                raise ConfigError(f"{source} (user {self.user!r}) cannot be read: {why}") from None
        if not secret or "\n" in secret:
            what = "is empty" if not secret else "holds more than one line"
            raise ConfigError(f"{source} (user {self.user!r}) {what}: it must hold one non-empty line")
        return self.user, secret


class Config(_Section):
    env: EnvConfig = Field(default_factory=EnvConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    replay: ReplayConfig = Field(default_factory=ReplayConfig)
    learn: LearnConfig = Field(default_factory=LearnConfig)
    explore: ExploreConfig = Field(default_factory=ExploreConfig)
    actor: ActorConfig = Field(default_factory=ActorConfig)
    infer: InferConfig = Field(default_factory=InferConfig)
    monitor: MonitorConfig = Field(default_factory=MonitorConfig)
    net: NetConfig = Field(default_factory=NetConfig)

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


def _set_path(tree: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = tree
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{dotted}: '{part}' is a value, not a section")
        node = child
    node[parts[-1]] = value


def _parse_scalar(text: str) -> Any:
    """Parse an override value: JSON where it parses (numbers, true/false, lists), else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value
    return base


def _format_errors(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        field = ".".join(str(p) for p in e["loc"]) or "<config>"
        got = e.get("input")
        lines.append(f"{field}: {e['msg']} (got {got!r})")
    return "invalid configuration:\n  " + "\n  ".join(lines)


def _scenario_name(tree: Mapping[str, Any]) -> str | None:
    """The scenario a (file + environment + overrides) tree resolves to; None if not a known name."""
    env = tree.get("env")
    name = env.get("scenario", "basic") if isinstance(env, Mapping) else "basic"
    return name if isinstance(name, str) and name in scenarios.SCENARIOS else None


def scenario_layer(tree: Mapping[str, Any]) -> dict[str, Any]:
    """The settings of the scenario ``tree`` resolves to, as a tree: the layer between the built-in
    defaults and the file (empty for basic, and for an unknown name, which validation then refuses)."""
    layer: dict[str, Any] = {}
    name = _scenario_name(tree)
    if name is not None:
        for dotted, value in scenarios.get(name).settings.items():
            _set_path(layer, dotted, copy.deepcopy(value))
    return layer


def load_config(
    path: str | Path | None = None,
    overrides: Iterable[str] | Mapping[str, Any] = (),
    environ: Mapping[str, str] | None = None,
) -> Config:
    """Build the validated config from the scenario's settings, a file, the environment and overrides
    (in that order; the scenario is the ``env.scenario`` the last three resolve to)."""
    tree: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {str(p)!r} does not exist")
        try:
            text = p.read_text()
            data = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
        except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"config file {str(p)!r} does not parse: {exc}") from exc
        if isinstance(data.get("net"), Mapping) and "password" in data["net"]:
            raise ConfigError(f"{p}: {_NO_PASSWORD_HERE}")
        _merge(tree, data)
    env = os.environ if environ is None else environ
    for key, value in sorted(env.items()):
        if key.startswith(ENV_PREFIX):
            dotted = key[len(ENV_PREFIX) :].lower().replace("__", ".")
            _set_path(tree, dotted, value if dotted == "net.password" else _parse_scalar(value))
    items = overrides.items() if isinstance(overrides, Mapping) else (_split(o) for o in overrides)
    for dotted, value in items:
        if dotted == "net.password":  # a command line shows in `ps` and in shell histories
            raise ConfigError(f"override net.password: {_NO_PASSWORD_HERE}")
        _set_path(tree, dotted, value)
    tree = _merge(scenario_layer(tree), tree)
    tree.setdefault("env", {})  # validated as the field env (not env's default factory): errors say env.*
    try:
        return Config.model_validate(tree)
    except ValidationError as exc:
        raise ConfigError(_format_errors(exc)) from None


def config_sources(
    path: str | Path | None = None,
    overrides: Iterable[str] = (),
    environ: Mapping[str, str] | None = None,
    flags: Mapping[str, str] | None = None,
) -> list[tuple[str, Any, str]]:
    """Every field of the resolved config as ``(section.field, value, source)``, where source is
    ``default``, ``scenario NAME`` (its settings in common/scenarios.py), ``NAME.cfg`` (the episode limit
    from the scenario's own .cfg), the file's path, the environment variable, ``--set``, or the flag
    ``flags`` names for a field set by one (``{"env.scenario": "--scenario"}``): what ``ncpdoom config
    show`` prints. The config is built (and validated) by :func:`load_config` itself."""
    cfg = load_config(path, overrides, environ)
    scenario = scenarios.get(cfg.env.scenario)
    file_tree: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        text = p.read_text()
        file_tree = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    env = os.environ if environ is None else environ
    from_env = {
        key[len(ENV_PREFIX) :].lower().replace("__", "."): key for key in env if key.startswith(ENV_PREFIX)
    }
    from_set = {_split(o)[0] for o in overrides}
    rows = []
    for section, fields in cfg.to_dict().items():
        for name, value in fields.items():
            dotted = f"{section}.{name}"
            if flags and dotted in flags:
                source = flags[dotted]
            elif dotted in from_set:
                source = "--set"
            elif dotted in from_env:
                source = from_env[dotted]
            elif isinstance(file_tree.get(section), Mapping) and name in file_tree[section]:
                source = str(path)
            elif dotted in scenario.settings:
                source = f"scenario {scenario.name}"
            elif dotted == "env.timeout_tics":
                source = f"{scenario.name}.cfg"
            else:
                source = "default"
            rows.append((dotted, value, source))
    return rows


def _split(override: str) -> tuple[str, Any]:
    if "=" not in override:
        raise ConfigError(f"override {override!r} must look like section.field=value")
    key, _, value = override.partition("=")
    return key.strip(), _parse_scalar(value.strip())
