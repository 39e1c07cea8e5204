"""A quick run of every ``ncpdoom bench`` benchmark: it runs, writes its JSON, and the LTC outputs match.

Tiny sizes (``--quick``); nothing here asserts a speed: these machines are shared and noisy, and the
real figures come from the full runs in docs/performance.md.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from services.bench.shared import format_table, interleave
from services.cli import main


def bench(tmp_path: Path, name: str, *extra: str) -> dict:
    out = tmp_path / f"{name}.json"
    assert main(["bench", name, "--quick", "--json", str(out), *extra]) == 0
    result = json.loads(out.read_text())
    assert result["name"] == name and "ratio" in result and "machine" in result
    return result


def finite(x: object) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def test_interleave_times_every_side_in_alternating_rounds() -> None:
    calls = {"a": 0, "b": 0}

    def side(name: str):
        def fn() -> None:
            calls[name] += 1

        return fn

    timing = interleave({"a": side("a"), "b": side("b")}, rounds=3, round_s=0.01)
    assert set(timing) == {"a", "b"} and all(t.rounds == 3 and t.wall_s > 0 for t in timing.values())
    assert calls["a"] >= timing["a"].calls and calls["b"] >= timing["b"].calls


def test_format_table_aligns_columns() -> None:
    text = format_table(("side", "rate"), [("raw", 1234.5), ("actor", 0.25)])
    lines = text.splitlines()
    assert len(lines) == 4 and len({len(line) for line in lines}) == 1
    assert "1,234" in text or "1,235" in text


def test_ltc_bench_outputs_match_ncps(tmp_path: Path) -> None:
    r = bench(tmp_path, "ltc")
    assert {c["case"] for c in r["cases"]} == {"inference", "train forward", "train forward+backward"}
    for case in r["cases"]:
        assert case["max_abs_diff"] <= 1e-5, case
        assert finite(case["ncps_ms"]) and finite(case["fast_ms"]) and finite(case["ratio"])
    assert r["max_abs_diff"] <= 1e-5 and finite(r["ratio"])


def test_learner_bench_reports_the_floor(tmp_path: Path) -> None:
    """Without a baseline (--quick): the update's time, its FLOPs counted from the model, the GEMM rate
    and the floor, per model; the floor is the FLOPs at the GEMM rate."""
    r = bench(tmp_path, "learner", "--models", "ncp,gru")
    assert r["baseline"] is None and r["ratio"] is None and set(r["models"]) == {"ncp", "gru"}
    for entry in r["models"].values():
        for key in ("ms_per_update", "gflop_per_update", "gemm_gflops", "floor_ms", "x_floor"):
            assert finite(entry[key]) and entry[key] > 0, key
        assert entry["floor_ms"] == pytest.approx(1e3 * entry["gflop_per_update"] / entry["gemm_gflops"])
        assert entry["x_floor"] == pytest.approx(entry["ms_per_update"] / entry["floor_ms"])


def test_learner_bench_against_a_baseline_tree(tmp_path: Path) -> None:
    """--baseline REV runs the update of that revision's tree in a child process, taking turns."""
    r = bench(tmp_path, "learner", "--models", "gru", "--baseline", "HEAD")
    entry = r["models"]["gru"]
    assert r["baseline"] == "HEAD" and finite(entry["baseline_ms_per_update"]) and finite(entry["speedup"])
    assert r["ratio"] == pytest.approx(entry["speedup"])


def test_actor_bench(tmp_path: Path) -> None:
    r = bench(tmp_path, "actor")
    assert len(r["raw_steps_per_s"]) >= 2 and all(finite(x) and x > 0 for x in r["raw_steps_per_s"])
    assert r["actor_steps_per_s"] and all(finite(x) and x > 0 for x in r["actor_steps_per_s"])
    assert r["experience_msgs_per_s"] > 0 and finite(r["ratio"])


@pytest.mark.parametrize(("scenario", "state_size"), [("basic", 23), ("deadly_corridor", 27)])
def test_transport_bench(tmp_path: Path, scenario: str, state_size: int) -> None:
    """Experience and weights of the scenario's geometry: one motor neuron per action (7 here)."""
    r = bench(tmp_path, "transport", "--receivers", "1", "--scenario", scenario)
    assert r["scenario"] == scenario and r["state_size"] == state_size
    assert r["message_bytes"] > 100_000 and r["codec_msgs_per_s"] > 0 and r["raw_msgs_per_s"] > 0
    assert finite(r["weights_latency_ms"]["median"]) and r["weights_receivers"] == 1
    assert finite(r["ratio"])


def test_scaling_bench_plumbing(tmp_path: Path) -> None:
    r = bench(tmp_path, "scaling", "--actors", "1", "--max-minutes", "0.35")
    (run,) = r["runs"]
    assert run["actors"] == 1 and run["exit_code"] == 0
    assert "env_steps_per_s" in run and "learner_seq_steps_per_s" in run


def test_fleet_bench_light_actors_reach_a_real_learner_and_monitor(tmp_path: Path) -> None:
    """4 light actors in 2 spawned processes (2 sessions each) against a real router, learner and
    monitor for a few seconds: the learner ingests their recorded experience, every actor receives the
    weights it publishes, and the monitor sees every actor's heartbeat."""
    r = bench(tmp_path, "fleet", "--actors", "4", "--sessions-per-process", "2", "--seconds", "4")
    (run,) = r["runs"]
    assert run["actors"] == 4 and run["processes"] == 2 and run["sessions_per_process"] == 2
    assert r["message_bytes"] > 0 and r["steps_per_message"] > 0 and r["actor_rate"]["msgs_per_s"] > 0
    # totals over the whole run: the windowed rates need the learner's stats, which a loaded machine
    # can delay past a short window
    assert run["offered_msgs_per_s"] > 0 and run["learner_env_steps_total"] > 0
    assert run["weights_arrivals_total"] > 0 and run["actor_weights_rejected"] == 0
    assert run["learner_rejected_total"] == 0
    for key in ("ingest_msgs_per_s", "ingest_mb_per_s", "ingest_sequences_per_s_accepted", "learner_dropped"):
        assert isinstance(run[key], float), key
    lat = run["weights_latency_ms"]
    if lat["samples"]:
        assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert run["monitor_actors_alive"] == 4
    assert run["rss_peak_mb"]["learner"] > 0 and run["rss_peak_mb"]["monitor"] > 0
    assert r["saturation"]["actors"] in (None, 4) and r["command"].startswith("ncpdoom bench fleet")
    # the same fleet with the replay-ratio limiter on (the default): the light actors obey its holds
    deployed = r["deployed"]
    assert deployed["rate_limit"] is True and run["rate_limit"] is False
    assert deployed["actors_held_s_total"] > 0 and deployed["monitor_actors_alive"] == 4


def test_solve_bench_plumbing(tmp_path: Path) -> None:
    """A score above basic's best possible one (about 95), so the run must end at its time budget whatever
    the machine's speed: only checks that runs start, stop and are reported."""
    r = bench(tmp_path, "solve", "--models", "gru", "--max-minutes", "0.25", "--until-score", "150")
    (run,) = r["runs"]
    assert run["model"] == "gru" and run["solved"] is False and run["wall_s"] > 0
    assert r["ratio"] is None


def test_learner_device_bench_runs_the_cpu_side_without_a_gpu(tmp_path: Path) -> None:
    import torch

    r = bench(tmp_path, "learner", "--device", "auto", "--models", "ncp,gru")
    assert r["compare"] == "devices" and set(r["models"]) == {"ncp", "gru"}
    for entry in r["models"].values():
        assert finite(entry["cpu"]["updates_per_s"]) and finite(entry["cpu"]["seq_steps_per_s"])
        if torch.cuda.is_available():
            assert finite(entry["gpu"]["peak_memory_mib"]) and finite(entry["speedup"])
    if not torch.cuda.is_available():
        assert r["gpu"] is False and r["ratio"] is None
        assert all(set(e) == {"cpu"} for e in r["models"].values())
        with pytest.raises(SystemExit, match="CUDA is not available"):
            main(["bench", "learner", "--quick", "--device", "cuda"])


def test_remote_bench_plumbing(tmp_path: Path) -> None:
    r = bench(tmp_path, "remote", "--actors", "1", "--max-env-steps", "40")
    assert set(r["summary"]) == {"local-1", "query-1", "pubsub-1"}
    for key, entry in r["summary"].items():
        assert finite(entry["steps_per_s_per_actor"]) and entry["steps_per_s_per_actor"] > 0, key
        assert finite(entry["latency_ms_p50"]), key
        if not key.startswith("local"):
            assert sum(entry["batch_sizes"].values()) > 0, key  # infer reported the batches it ran
    assert r["faster_transport"] in ("query", "pubsub") and finite(r["ratio"])


def test_bench_noise_measures_each_frame_source(tmp_path: Path) -> None:
    r = bench(tmp_path, "noise")
    paper, render = r["noise_std"]["paper sigma 50"], r["noise_std"]["render sigma 50"]
    assert 7.0 < paper["std_at_input"] < 11.0 and 18.0 < render["std_at_input"] < 25.0
    assert 14.0 < r["render_sigma_matching_paper_50"] < 24.0
    assert set(r["step_ms"]) == {"render clean", "paper clean", "render sigma 50", "paper sigma 50"}
    assert all(finite(v) and v > 0 for v in r["step_ms"].values()) and finite(r["clean_shift_gray_levels"])
