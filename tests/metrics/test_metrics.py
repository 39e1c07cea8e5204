"""The monitor's figures, against values computed by hand; the CSV and summary files."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import pytest

from common.metrics import run_metrics
from common.metrics.run_metrics import EpisodeCsv, RunMetrics, read_episodes_csv
from common.wire import codec, schema
from common.wire.schema import EpisodeRecord, Heartbeat, LearnerStats


def ep(
    actor: str = "a0",
    mode: schema.Mode = "train",
    success: bool = True,
    steps: int = 10,
    score: float = 50.0,
    aborted: bool = False,
    n: int = 0,
    version: int = 1,
) -> EpisodeRecord:
    return EpisodeRecord(
        actor=actor,
        episode=n,
        success=success,
        steps=steps,
        tics=steps * 4,
        score=score,
        policy_version=version,
        mode=mode,
        aborted=aborted,
        time=1000.0 + n,
    )


def test_empty_summary_has_the_contract_with_nulls() -> None:
    s = RunMetrics("r", window=100, start_time=100.0).build_summary(now=103.0)
    for key in (
        "run",
        "time",
        "uptime_s",
        "window",
        "train",
        "eval",
        "env_steps",
        "env_steps_per_s",
        "learner",
        "actors_alive",
        "actors",
        "policy_lag",
        "rejected_messages",
        "dropped_messages",
    ):
        assert key in s, key
    assert s["run"] == "r" and s["time"] == 103.0 and s["uptime_s"] == 3.0 and s["window"] == 100
    for mode in ("train", "eval"):
        w = s[mode]
        assert w["episodes"] == 0 and w["window_episodes"] == 0 and not w["window_full"]
        assert w["success_rate"] is None and w["mean_score"] is None and w["mean_steps"] is None
        assert w["mean_tics"] is None
    for key in ("updates", "updates_per_s", "policy_version", "loss", "mean_q", "replay_size"):
        assert s["learner"][key] is None
    assert s["actors_alive"] == 0 and s["env_steps"] == 0 and s["policy_lag"] is None
    json.loads(codec.summary_json(s))  # encodable


def test_windows_by_mode_roll_and_keep_aborted_apart() -> None:
    m = RunMetrics("r", window=3)
    for i, (success, score) in enumerate([(False, -300.0), (True, 80.0), (True, 60.0), (False, -100.0)]):
        m.add_episode(ep(success=success, score=score, steps=10 * (i + 1), n=i), now=10.0)
    m.add_episode(ep(aborted=True, success=False, score=-999.0, steps=5), now=10.0)
    m.add_episode(ep(mode="eval", score=90.0, steps=7), now=10.0)
    s = m.build_summary(now=11.0)
    tr = s["train"]
    # window holds the last 3 finished train episodes: scores 80, 60, -100; steps 20, 30, 40
    assert tr["episodes"] == 4 and tr["aborted"] == 1 and tr["window_episodes"] == 3 and tr["window_full"]
    assert tr["success_rate"] == pytest.approx(2 / 3)
    assert tr["mean_score"] == pytest.approx(40 / 3)
    assert tr["mean_steps"] == pytest.approx(30.0) and tr["mean_tics"] == pytest.approx(120.0)
    assert tr["std_score"] == pytest.approx(
        math.sqrt(((80 - 40 / 3) ** 2 + (60 - 40 / 3) ** 2 + (-100 - 40 / 3) ** 2) / 2)
    )
    assert s["eval"]["std_score"] is None  # one episode: no sample std
    ev = s["eval"]
    assert ev["episodes"] == 1 and ev["success_rate"] == 1.0 and ev["mean_score"] == 90.0
    # env steps from episodes: 10+20+30+40 + 5 (aborted) + 7
    assert s["env_steps"] == 112
    assert s["actors"]["a0"]["episodes"] == 6


def test_presence_from_tokens_and_heartbeats() -> None:
    m = RunMetrics("r", stale_after_s=5.0)
    m.set_alive("actor", "a0", True, now=0.0)
    m.set_alive("actor", "a1", True, now=0.0)
    m.set_alive("learner", "l0", True, now=0.0)
    m.add_heartbeat(Heartbeat("actor", "a0", env_steps=100, steps_per_s=50.0), now=1.0)
    m.add_heartbeat(Heartbeat("actor", "a1", env_steps=200, steps_per_s=25.0), now=1.0)
    s = m.build_summary(now=2.0)
    assert s["actors_alive"] == 2 and s["alive"] == {"actor": 2, "learner": 1}
    assert s["env_steps"] == 300 and s["env_steps_per_s"] == 75.0 and s["learner"]["alive"]
    # a1 keeps beating, a0 goes silent (hung: token still held), then a1's token goes (killed)
    m.add_heartbeat(Heartbeat("actor", "a1", env_steps=400, steps_per_s=25.0), now=6.5)
    s = m.build_summary(now=7.0)
    assert s["actors"]["a0"]["state"] == "hung" and s["actors"]["a1"]["state"] == "alive"
    assert s["actors_alive"] == 1 and s["env_steps"] == 500 and s["env_steps_per_s"] == 25.0
    m.set_alive("actor", "a1", False, now=7.5)
    s = m.build_summary(now=8.0)
    assert s["actors_alive"] == 0 and s["actors"]["a1"] == {
        **s["actors"]["a1"],
        "alive": False,
        "state": "gone",
    }


def test_a_wall_clock_step_makes_no_process_hung_or_gone() -> None:
    """Liveness is judged on the monotonic clock: the wall clock stepped a day either way moves the
    summary's time and last_seen, never a state; only monotonic silence makes a process hung."""
    m = RunMetrics("r", stale_after_s=5.0, start_time=1000.0, start_mono=0.0)
    m.set_alive("actor", "a0", True, now=1000.0)
    mono = 0.0
    for step in (86400.0, -86400.0, 0.0):
        for _ in range(10):
            mono += 1.0
            beat = Heartbeat("actor", "a0", env_steps=int(mono))
            m.add_heartbeat(beat, now=1000.0 + step + mono, mono=mono)
            s = m.build_summary(now=1000.0 + step + mono, mono=mono + 0.5)
            assert s["actors"]["a0"]["state"] == "alive", (step, mono)
        assert s["time"] == 1000.0 + step + mono and s["uptime_s"] == mono + 0.5
        assert s["actors"]["a0"]["last_seen"] == 1000.0 + step + mono
    s = m.build_summary(now=1000.0 + mono, mono=mono + 6.0)  # 6 s of silence on the monotonic clock
    assert s["actors"]["a0"]["state"] == "hung"


def test_the_offset_file_steps_the_wall_clock_at_once(tmp_path: Path) -> None:
    from common.clock import SteppableClock

    path = tmp_path / "offset"
    clock = SteppableClock(path)
    assert abs(clock() - time.time()) < 1.0  # no file: no offset
    path.write_text("3600\n")
    assert abs(clock() - time.time() - 3600) < 1.0
    tmp = tmp_path / "offset.tmp"
    tmp.write_text("-86400.5\n")
    tmp.replace(path)  # as the soak writes it: a new file renamed over the old
    assert abs(clock() - time.time() + 86400.5) < 1.0
    path.write_text("nan")  # unreadable as a finite number: no offset
    assert abs(clock() - time.time()) < 1.0
    assert abs(SteppableClock(None)() - time.time()) < 1.0


def test_restarted_actor_keeps_the_step_total() -> None:
    m = RunMetrics("r")
    m.set_alive("actor", "a0", True, now=0.0)
    m.add_heartbeat(Heartbeat("actor", "a0", env_steps=1000), now=1.0)
    m.set_alive("actor", "a0", False, now=2.0)
    m.set_alive("actor", "a0", True, now=3.0)
    m.add_heartbeat(Heartbeat("actor", "a0", env_steps=30), now=4.0)
    assert m.build_summary(now=4.0)["env_steps"] == 1030


def test_rate_without_heartbeats_comes_from_the_step_counter() -> None:
    m = RunMetrics("r")
    m.build_summary(now=0.0)
    m.add_episode(ep(steps=100), now=1.0)
    m.add_episode(ep(steps=100), now=2.0)
    assert m.build_summary(now=4.0)["env_steps_per_s"] == pytest.approx(50.0)


def test_learner_stats_and_message_counts() -> None:
    m = RunMetrics("r")
    shown: dict[str, Any] = {
        "updates": 50,
        "updates_per_s": 5.0,
        "policy_version": 7,
        "loss": 0.5,
        "mean_q": 0.3,
    }
    shown |= {"replay_size": 900}  # as the summary's learner section shows them
    m.add_stats(LearnerStats(**shown, policy_lag=1.25, rejected_messages=2, dropped_messages=3), now=5.0)
    s = m.build_summary(now=6.0, rejected_messages=4, dropped_messages=1, reject_reasons={"episode": 4})
    assert {k: s["learner"][k] for k in shown} == shown
    assert s["policy_lag"] == 1.25 and s["rejected_messages"] == 6 and s["dropped_messages"] == 4
    assert s["monitor"]["reject_reasons"] == {"episode": 4}
    assert "learner upd 50" in run_metrics.format_line(s)


def test_csv_round_trip_and_resume(tmp_path) -> None:
    path = tmp_path / "run" / "episodes.csv"
    records = [ep(n=0), ep(mode="eval", success=False, score=-12.5, n=1), ep(aborted=True, n=2)]
    with EpisodeCsv(path) as f:
        for r in records[:2]:
            f.append(r)
    with EpisodeCsv(path) as f:  # reopening appends, no second header
        f.append(records[2])
    lines = path.read_text().splitlines()
    assert lines[0].split(",") == list(run_metrics.CSV_COLUMNS) and len(lines) == 4
    got, bad = read_episodes_csv(path)
    assert got == records and bad == 0

    m = RunMetrics("r", window=10)
    assert m.restore(got) == 3
    s = m.build_summary(now=2000.0)
    assert s["train"]["episodes"] == 1 and s["train"]["aborted"] == 1 and s["eval"]["mean_score"] == -12.5
    assert s["env_steps"] == 30 and s["monitor"]["restored_episodes"] == 3
    m.set_alive("actor", "a0", True, now=2000.0)
    assert m.build_summary(now=2000.0)["actors"]["a0"]["episodes"] == 3


def test_csv_is_read_from_its_gzip_copy_where_the_plain_file_is_gone(tmp_path) -> None:
    """docs/results commits episodes.csv.gz; the curves read it as they read the plain file."""
    import gzip

    path = tmp_path / "episodes.csv"
    records = [ep(n=0), ep(mode="eval", success=False, score=-12.5, n=1)]
    with EpisodeCsv(path) as f:
        for r in records:
            f.append(r)
    packed = tmp_path / "episodes.csv.gz"
    packed.write_bytes(gzip.compress(path.read_bytes()))
    path.unlink()
    assert read_episodes_csv(path) == (records, 0)
    packed.write_bytes(gzip.compress(b"a,b\n1,2\n"))
    assert read_episodes_csv(path) == ([], 1)  # other columns: the row is counted as bad, not raised


def test_csv_survives_a_torn_line_and_other_columns(tmp_path) -> None:
    path = tmp_path / "episodes.csv"
    with EpisodeCsv(path) as f:
        f.append(ep(n=0))
    with path.open("a") as f:
        f.write("a0,1,Tr")  # a crash mid-row
    with EpisodeCsv(path) as f:
        f.append(ep(n=2))
    got, bad = read_episodes_csv(path)
    assert [r.episode for r in got] == [0, 2] and bad == 1

    other = tmp_path / "old.csv"
    other.write_text("a,b\n1,2\n")
    with EpisodeCsv(other) as f:
        f.append(ep())
    assert read_episodes_csv(other)[0] == [ep()]
    assert len(list(tmp_path.glob("old.csv.*.old"))) == 1
    assert read_episodes_csv(tmp_path / "missing.csv") == ([], 0)


def test_summary_file_is_written_atomically(tmp_path) -> None:
    s = RunMetrics("r").build_summary(now=1.0)
    run_metrics.write_summary(tmp_path / "summary.json", s)
    body = json.loads((tmp_path / "summary.json").read_text())
    assert body["v"] == schema.SCHEMA_VERSION and body["kind"] == "summary" and body["run"] == "r"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_the_summary_names_its_scenario_and_reports_kills_and_health(tmp_path) -> None:
    m = RunMetrics("r", window=10, scenario="defend_the_center")
    for n, (kills, health) in enumerate([(3, -4.0), (5, 0.0), (1, -10.0)]):
        m.add_episode(
            EpisodeRecord("a0", n, kills > 0, 90, 360, kills - 1.0, 1, "eval", kills=kills, health=health),
            now=1.0,
        )
    m.add_episode(EpisodeRecord("a0", 9, False, 10, 40, -1.0, 1, "train", kills=0, health=12.5), now=1.0)
    s = m.build_summary(now=2.0)
    assert s["scenario"] == "defend_the_center"
    assert s["eval"]["mean_kills"] == pytest.approx(3.0) and s["eval"]["mean_health"] == pytest.approx(
        -14 / 3
    )
    assert s["train"]["mean_kills"] == 0.0 and s["train"]["mean_health"] == 12.5
    assert codec.summary_model(s).scenario == "defend_the_center"
    line = run_metrics.format_line(s)
    assert "score -1.0 kills 0.0 hp 12 |" in line and "score 2.0 kills 3.0 hp -5 |" in line
    # basic: no kills or health columns
    assert " kills " not in run_metrics.format_line(RunMetrics("r").build_summary(now=1.0))
    # a summary without a scenario, kills or health (the older format) still reads as basic's
    old = json.loads(codec.summary_json(s))
    del old["scenario"]
    for mode in ("train", "eval"):
        del old[mode]["mean_kills"], old[mode]["mean_health"]
    model = codec.summary_model(old)
    assert model.scenario == "basic" and model.eval.mean_kills is None
    assert RunMetrics("r").build_summary(now=1.0)["scenario"] == "basic"


def test_an_episodes_csv_from_before_the_kills_and_health_columns_still_restores(tmp_path) -> None:
    path = tmp_path / "episodes.csv"
    with EpisodeCsv(path) as f:
        f.append(ep(n=1))
        f.append(
            EpisodeRecord("a0", 2, True, 5, 20, 1.0, 1, "eval", kills=2, health=50.0, scenario="take_cover")
        )
    records, bad = read_episodes_csv(path)
    assert (
        bad == 0
        and records[1].kills == 2
        and records[1].health == 50.0
        and records[1].scenario == "take_cover"
    )
    old_columns = [c for c in run_metrics.CSV_COLUMNS if c not in ("kills", "health", "scenario")]
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    keep = [header.index(c) for c in old_columns]
    path.write_text("\n".join(",".join(line.split(",")[i] for i in keep) for line in lines) + "\n")
    records, bad = read_episodes_csv(path)
    assert bad == 0 and len(records) == 2
    assert records[1].kills == 0 and records[1].health == 0.0 and records[1].scenario == "basic"


def test_scores_are_printed_with_the_decimals_their_scale_needs() -> None:
    """my_way_home's scores lie within [-0.21, 1]: one decimal printed 0.356 and 0.124 alike as 0.4/0.1."""
    from common.agent.evaluation import EvalReport
    from common.metrics.run_metrics import score_decimals

    assert [score_decimals(x) for x in (1171.4, -82.9, 10.0, 9.5, -1.0, 0.36, -0.21, 0.0)] == [
        1,
        1,
        1,
        2,
        2,
        3,
        3,
        3,
    ]

    def episode(score: float) -> EpisodeRecord:
        return EpisodeRecord(
            actor="eval",
            episode=0,
            success=score > 0,
            steps=100,
            tics=800,
            score=score,
            policy_version=1,
            mode="eval",
        )

    small = EvalReport(
        "ckpt", "ncp", 0.0, 0, [[episode(0.95), episode(-0.21)], [episode(0.5), episode(-0.21)]]
    )
    table = small.table()
    # the test means, and the overall mean ± their sample std
    assert "0.370" in table and "0.145" in table and " 0.258 ± 0.159" in table
    basic = EvalReport(
        "ckpt", "ncp", 0.0, 0, [[episode(80.0), episode(70.0)], [episode(90.0), episode(60.0)]]
    )
    assert "75.0 ± 0.0" in basic.table()  # basic's scale keeps its one decimal
