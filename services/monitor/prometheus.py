"""The monitor's figures for Prometheus: ``/metrics`` on the dashboard's port (docs/dashboard.md).

:class:`SummaryCollector` turns the latest published summary (common/metrics/run_metrics.py) into metric
families at each scrape, so ``/metrics`` and ``/summary.json`` always tell the same figures. It lives in
a private :class:`~prometheus_client.CollectorRegistry`: none of the client's default process or
platform collectors mix in. :func:`exposition` writes it in the format the scraper asks for:
OpenMetrics 1.0 for ``Accept: application/openmetrics-text`` (what Prometheus sends), else the classic
text format 0.0.4.

Every name starts with ``ncpdoom_`` and carries its unit (``_total`` counters, ``_seconds``,
``_ratio`` for shares in [0, 1]); every sample has a ``run`` label. A figure the summary does not know
yet (null: no episode in the window, no learner stats yet) has no sample, rather than a made-up zero.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from prometheus_client import exposition as _exposition
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    InfoMetricFamily,
    StateSetMetricFamily,
)
from prometheus_client.registry import Collector, CollectorRegistry

PREFIX = "ncpdoom_"
ACTOR_STATES = ("alive", "hung", "gone")  # common/wire/schema.py ActorFigures.state

Kind = Literal["counter", "gauge", "info", "stateset"]
Labels = tuple[str, ...]


@dataclass(frozen=True, slots=True)
class Spec:
    """One metric family: its type, its labels beyond ``run``, its help text, and the unit its name
    ends with (OpenMetrics' ``# UNIT`` line)."""

    kind: Kind
    labels: Labels
    help: str
    unit: str = ""


# name (without the prefix, and without the `_total`/`_info` suffix the client adds) -> its family.
# docs/dashboard.md's table lists each one (checked by tests/monitor/test_prometheus.py).
METRICS: dict[str, Spec] = {
    "run": Spec("info", ("scenario",), "The run this monitor follows, and its scenario."),
    "updated_timestamp_seconds": Spec("gauge", (), "Unix time the latest summary was built.", "seconds"),
    "monitor_uptime_seconds": Spec("gauge", (), "Seconds since this monitor started.", "seconds"),
    "episodes": Spec("counter", ("mode",), "Finished episodes (not aborted) of the run, by mode."),
    "episodes_aborted": Spec("counter", ("mode",), "Aborted episodes of the run, by mode."),
    "window_episodes": Spec("gauge", ("mode",), "Episodes in the rolling window, by mode."),
    "success_ratio": Spec("gauge", ("mode",), "Share of successes in the rolling window.", "ratio"),
    "score_mean": Spec("gauge", ("mode",), "Mean game score in the rolling window."),
    "score_std": Spec("gauge", ("mode",), "Sample std (ddof 1) of the game score in the rolling window."),
    "episode_steps_mean": Spec("gauge", ("mode",), "Mean agent steps per episode in the rolling window."),
    "env_steps": Spec("counter", (), "Environment steps of the run."),
    "env_steps_per_second": Spec("gauge", (), "Environment steps per second, all actors."),
    "actors_alive": Spec("gauge", (), "Actors with their token present and heartbeats fresh."),
    "processes_alive": Spec("gauge", ("role",), "Processes alive, by role."),
    "policy_lag": Spec("gauge", (), "Mean policy versions recent sequences lagged the learner's."),
    "learner_alive": Spec("gauge", (), "1 while a learner's token is present and its heartbeats fresh."),
    "learner_updates": Spec("counter", (), "Gradient updates since the learner started."),
    "learner_updates_per_second": Spec("gauge", (), "Gradient updates per second."),
    "learner_samples_per_second": Spec("gauge", (), "Sequence-steps trained per second."),
    "learner_policy_version": Spec("gauge", (), "The latest published weights version."),
    "learner_loss": Spec("gauge", (), "Mean loss over the last stats period."),
    "learner_mean_q": Spec("gauge", (), "Mean Q-value over the last stats period."),
    "learner_replay_sequences": Spec("gauge", (), "Sequences in replay."),
    "learner_replay_ratio": Spec(
        "gauge", (), "Achieved replay ratio: sequence-steps trained per env step received, last 30 s."
    ),
    "learner_replay_ratio_target": Spec("gauge", (), "The replay ratio the limiter aims at."),
    "learner_actors_held": Spec("gauge", (), "1 while the learner tells the actors to hold."),
    "learner_held_ratio": Spec(
        "gauge", (), "Share of the last stats period the actors were told to hold.", "ratio"
    ),
    "learner_holds": Spec("counter", (), "Holds begun since the learner started."),
    "rejected_messages": Spec(
        "counter", ("role",), "Malformed or out-of-bounds messages refused, by the role that refused them."
    ),
    "rejected_by_reason": Spec(
        "counter", ("role", "reason"), "The monitor's and the learner's refusals, by reason."
    ),
    "dropped_messages": Spec(
        "counter", ("role", "reason"), "Messages dropped unread by the monitor and the learner, by reason."
    ),
    "actor_state": Spec("stateset", ("actor",), "Each actor's state: alive, hung or gone."),
    "actor_episodes": Spec("counter", ("actor",), "Episodes the monitor got from each actor."),
    "actor_env_steps": Spec("counter", ("actor",), "Environment steps of each actor, over its restarts."),
    "actor_env_steps_per_second": Spec("gauge", ("actor",), "Each actor's environment steps per second."),
    "actor_buffered_sequences": Spec("gauge", ("actor",), "Sequences each actor holds unsent."),
    "actor_dropped_sequences": Spec("counter", ("actor",), "Sequences each actor dropped unsent."),
    "actor_held": Spec("gauge", ("actor",), "1 while an alive actor holds at the learner's word."),
}


def exposed_name(name: str) -> str:
    """The name a scrape shows for the family ``name`` of :data:`METRICS` (``_total``, ``_info``)."""
    suffix = {"counter": "_total", "info": "_info"}.get(METRICS[name].kind, "")
    return PREFIX + name + suffix


def _number(value: Any) -> float | None:
    if isinstance(value, bool):
        return float(value)
    return float(value) if isinstance(value, int | float) else None


def _values(s: Mapping[str, Any]) -> dict[str, list[tuple[Labels, Any]]]:
    """Each family's (label values beyond ``run``, value) of one summary."""
    out: dict[str, list[tuple[Labels, Any]]] = {name: [] for name in METRICS}

    def put(name: str, value: Any, *labels: str) -> None:
        out[name].append((labels, value))

    put("updated_timestamp_seconds", s.get("time"))
    put("monitor_uptime_seconds", s.get("uptime_s"))
    for mode in ("train", "eval"):
        m = s.get(mode) or {}
        put("episodes", m.get("episodes"), mode)
        put("episodes_aborted", m.get("aborted"), mode)
        put("window_episodes", m.get("window_episodes"), mode)
        put("success_ratio", m.get("success_rate"), mode)
        put("score_mean", m.get("mean_score"), mode)
        put("score_std", m.get("std_score"), mode)
        put("episode_steps_mean", m.get("mean_steps"), mode)
    put("env_steps", s.get("env_steps"))
    put("env_steps_per_second", s.get("env_steps_per_s"))
    put("actors_alive", s.get("actors_alive"))
    for role, n in sorted((s.get("alive") or {}).items()):
        put("processes_alive", n, role)
    put("policy_lag", s.get("policy_lag"))
    ln = s.get("learner") or {}
    for name, field in (
        ("learner_alive", "alive"),
        ("learner_updates", "updates"),
        ("learner_updates_per_second", "updates_per_s"),
        ("learner_samples_per_second", "samples_per_s"),
        ("learner_policy_version", "policy_version"),
        ("learner_loss", "loss"),
        ("learner_mean_q", "mean_q"),
        ("learner_replay_sequences", "replay_size"),
        ("learner_replay_ratio", "replay_ratio"),
        ("learner_replay_ratio_target", "replay_ratio_target"),
        ("learner_actors_held", "actors_held"),
        ("learner_held_ratio", "held_share"),
        ("learner_holds", "holds"),
    ):
        put(name, ln.get(field))
    for role, n in sorted((s.get("rejected_by_role") or {}).items()):
        put("rejected_messages", n, role)
    mon = s.get("monitor") or {}
    for role, reasons in (("monitor", mon.get("reject_reasons")), ("learner", ln.get("reject_reasons"))):
        for reason, n in sorted((reasons or {}).items()):
            put("rejected_by_reason", n, role, reason)
    for reason, n in sorted((mon.get("drop_reasons") or {}).items()):
        put("dropped_messages", n, "monitor", reason)
    learner_dropped = ln.get("dropped_messages")
    if learner_dropped is not None:
        # The learner counts its drops in all and those over the size limit: the rest found its
        # ingest queue full (common/wire/inbox.py's two reasons).
        oversize = ln.get("dropped_oversize") or 0
        put("dropped_messages", oversize, "learner", "oversize")
        put("dropped_messages", learner_dropped - oversize, "learner", "queue full")
    for actor, a in sorted((s.get("actors") or {}).items()):
        put("actor_state", a.get("state"), actor)
        put("actor_episodes", a.get("episodes"), actor)
        put("actor_env_steps", a.get("env_steps"), actor)
        put("actor_env_steps_per_second", a.get("steps_per_s"), actor)
        put("actor_buffered_sequences", a.get("buffered_sequences"), actor)
        put("actor_dropped_sequences", a.get("dropped_sequences"), actor)
        put("actor_held", a.get("held"), actor)
    return out


class SummaryCollector(Collector):
    """Metric families of the summary ``latest()`` returns at each scrape (None: none published yet,
    when only ``ncpdoom_run_info`` is shown)."""

    def __init__(self, run: str, scenario: str, latest: Callable[[], Mapping[str, Any] | None]) -> None:
        self.run, self.scenario, self.latest = run, scenario, latest

    def describe(self) -> Iterable[Any]:
        return list(self._families(None))

    def collect(self) -> Iterable[Any]:
        return list(self._families(self.latest()))

    def _families(self, summary: Mapping[str, Any] | None) -> Iterator[Any]:
        values = _values(summary) if summary is not None else {}
        for name, spec in METRICS.items():
            full, labels = PREFIX + name, ["run", *spec.labels]
            if spec.kind == "info":
                info = InfoMetricFamily(full, spec.help, labels=["run"])
                info.add_metric([self.run], {"scenario": self.scenario})
                yield info
                continue
            family: Any
            if spec.kind == "counter":
                family = CounterMetricFamily(full, spec.help, labels=labels, unit=spec.unit)
            elif spec.kind == "stateset":
                family = StateSetMetricFamily(full, spec.help, labels=labels)
            else:
                family = GaugeMetricFamily(full, spec.help, labels=labels, unit=spec.unit)
            for label_values, value in values.get(name, []):
                if spec.kind == "stateset":
                    if value in ACTOR_STATES:
                        family.add_metric([self.run, *label_values], {st: st == value for st in ACTOR_STATES})
                    continue
                number = _number(value)
                if number is not None:
                    family.add_metric([self.run, *label_values], number)
            yield family


def registry(run: str, scenario: str, latest: Callable[[], Mapping[str, Any] | None]) -> CollectorRegistry:
    """A private registry holding only the :class:`SummaryCollector` of ``latest``."""
    reg = CollectorRegistry(auto_describe=True)
    reg.register(SummaryCollector(run, scenario, latest))
    return reg


def exposition(reg: CollectorRegistry, accept: str | None) -> tuple[bytes, str]:
    """(body, content type) of a scrape, in the format the ``Accept`` header asks for (OpenMetrics or
    the text format 0.0.4), chosen by prometheus_client's own negotiation."""
    encoder, content_type = _exposition.choose_encoder(accept or "")
    return encoder(reg), content_type
