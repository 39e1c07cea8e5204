"""The paper's experiments as commands: eval (checked against a scripted ground truth), the noise
test, the JSON schema, eval over Zenoh, video, explain (Table 4) and compare (real short `up` runs)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import vizdoom as vzd
from processes import Procs, still_running, tree, wait_for

from common.agent.evaluation import AimPolicy, check_eval_json, run_tests
from common.agent.models import build_model, make_wiring
from common.config import Config, EnvConfig, load_config
from common.env.doom import SCENARIO, DoomEnv, monster_geometry
from common.env.preprocess import resize_area
from common.learning.checkpoint import load_checkpoint, save_run_checkpoint
from services import bus, cli
from services.experiments import sources

REPO = Path(__file__).resolve().parents[2]


def make_checkpoint(run_dir: Path, cfg: Config) -> Path:
    """A real checkpoint file of a freshly initialised network (what the learner writes)."""
    torch.manual_seed(0)
    model = build_model(cfg.model, cfg.env.frame_size)
    state = model.state_dict()
    save_run_checkpoint(
        run_dir,
        model_state=state,
        target_state=state,
        optimizer_state={},
        counters={"updates": 0, "env_steps": 0},
        config=cfg.to_dict(),
    )
    return run_dir / "checkpoints" / "latest.pt"


# --------------------------------------------------------------------------------------------- ground truth


@pytest.mark.timeout(120)
def test_scripted_aim_scores_near_the_ceiling_through_the_eval_path() -> None:
    """A policy that knows where the monster is (the game's object positions) scores ~80 (the known
    ceiling); the same run_tests that `ncpdoom eval` uses must report that."""
    report = run_tests(EnvConfig(), AimPolicy(), tests=2, episodes=15, seed=101)
    overall = report.overall
    assert overall.episodes == 30
    assert overall.success_rate >= 0.95
    assert 70.0 <= overall.mean_score <= 95.0
    # a kill is +106, each shot -5, each tic -1; the kill can land inside the last 4-tic step
    for test in report.tests:
        for r in test:
            assert r.success and r.score <= 101 - (r.tics - 3)
            assert r.tics <= r.steps * 4
    check_eval_json(report.to_json())


def test_monster_bearing_agrees_with_the_screen() -> None:
    """+ bearing = left of the view: the monster's label on screen is left of centre, and vice versa."""
    game = vzd.DoomGame()
    game.load_config(str(SCENARIO))
    game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
    game.set_window_visible(False)
    game.set_objects_info_enabled(True)
    game.set_labels_buffer_enabled(True)
    game.set_seed(11)
    game.init()
    checked = 0
    try:
        for _ in range(12):
            game.new_episode()
            state = game.get_state()
            assert state is not None and state.labels is not None
            geometry = monster_geometry(state.objects)
            assert geometry is not None  # the monster stands in view at the start
            bearing, offset = geometry
            label = next(lb for lb in state.labels if lb.object_name == "Cacodemon")
            centre = label.x + label.width / 2 - 80
            assert np.sign(bearing) == np.sign(offset)
            if abs(centre) > 6:
                assert np.sign(bearing) == -np.sign(centre), (bearing, centre)
                checked += 1
    finally:
        game.close()
    assert checked >= 6


def test_record_tics_plays_the_same_game() -> None:
    """Tic-by-tic stepping (for video) gives the same rewards, scores and tics as make_action."""
    acts = np.random.default_rng(0).integers(3, size=120)
    runs = []
    for record in (False, True):
        env = DoomEnv(EnvConfig(), seed=7, record_tics=record)
        out, frames = [], 0
        env.reset()
        for a in acts:
            _, r, te, tr, info = env.step(int(a))
            out.append((r, te, tr, info["score"], info["tics"]))
            frames += len(env.tic_frames)
            if te or tr:
                env.reset()
        env.close()
        runs.append((out, frames))
    assert runs[0][0] == runs[1][0]
    assert runs[0][1] == 0 and runs[1][1] >= 0.95 * 4 * len(acts)


# --------------------------------------------------------------------------------------------- noise


def clipped_noise_moments(level: int, sigma: float) -> tuple[float, float]:
    """E[d] and E[d^2] of d = clip(round(level + N(0, sigma^2)), 0, 255) - level."""

    def cdf(x: float) -> float:
        return 0.5 * (1 + math.erf(x / (sigma * math.sqrt(2))))

    m1 = m2 = 0.0
    for k in range(256):
        lo = -math.inf if k == 0 else k - 0.5 - level
        hi = math.inf if k == 255 else k + 0.5 - level
        p = cdf(hi) - cdf(lo)
        m1 += p * (k - level)
        m2 += p * (k - level) ** 2
    return m1, m2


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sigma", [0.0, 50.0])
def test_noise_through_the_eval_path(sigma: float) -> None:
    """On the 160x120 gray render (the old test, by name): sigma 0 leaves every frame as the engine drew
    it; sigma 50 perturbs it by exactly the amount a clipped N(0, 50^2) predicts for each grey level."""
    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def observer(env: DoomEnv, obs: np.ndarray, info: dict) -> None:
        assert env.clean_frame is not None and env.raw_frame is not None
        seen.append((env.clean_frame.copy(), env.raw_frame.copy(), obs.copy()))

    cfg = EnvConfig(noise_sigma=sigma, frame_source="render")
    report = run_tests(cfg, AimPolicy(), tests=1, episodes=4, seed=5, observer=observer)
    assert report.noise_sigma == sigma and len(seen) >= 8
    assert report.extra["noise"] == {"sigma": sigma, "width": 160, "height": 120, "format": "GRAY8"}
    clean = np.stack([c for c, _, _ in seen]).astype(np.int64)
    raw = np.stack([r for _, r, _ in seen]).astype(np.int64)
    if sigma == 0:
        assert np.array_equal(clean, raw)
        for c, _, obs in seen:
            assert np.array_equal(obs, resize_area(c, 85))
        return
    for _, r, obs in seen:
        assert np.array_equal(obs, resize_area(r, 85))  # the agent sees the noisy frame, resized
    table = np.array([clipped_noise_moments(v, sigma) for v in range(256)])
    d = raw - clean
    expected_mean, expected_ms = table[clean, 0].mean(), table[clean, 1].mean()
    assert abs(d.mean() - expected_mean) < 0.5
    assert np.sqrt((d**2).mean()) == pytest.approx(np.sqrt(expected_ms), rel=0.01)
    assert 35 < np.sqrt(expected_ms) <= 50  # clipping at 0 and 255 shrinks the effective sigma


@pytest.mark.timeout(120)
def test_paper_state_noise_through_the_eval_path() -> None:
    """The default noise test: the agent's frame is the noisy 320x240 RGB24 frame turned gray (BT.601),
    then resized; without noise the same frame source gives the clean frame's gray."""
    from common.env.preprocess import rgb_to_gray

    for sigma in (0.0, 50.0):
        seen: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

        def observer(env: DoomEnv, obs: np.ndarray, info: dict, into: list = seen) -> None:
            assert env.clean_frame is not None and env.raw_frame is not None
            into.append((env.clean_frame.copy(), env.raw_frame.copy(), obs.copy()))

        cfg = EnvConfig(noise_sigma=sigma, frame_source="paper")
        report = run_tests(cfg, AimPolicy(), tests=1, episodes=2, seed=5, observer=observer)
        assert report.extra["noise"] == {"sigma": sigma, "width": 320, "height": 240, "format": "RGB24"}
        assert report.extra["frame_source"] == "paper"
        for clean, raw, obs in seen:
            assert clean.shape == (240, 320, 3) and raw.shape == (240, 320)
            assert np.array_equal(obs, resize_area(raw, 85))
            gap = np.abs(raw.astype(float) - rgb_to_gray(clean)).mean()
            assert gap == 0 if sigma == 0 else gap > 10


# --------------------------------------------------------------------------------------------- eval command


@pytest.mark.timeout(120)
def test_eval_draws_its_progress_bar_on_a_terminal_only(tmp_path: Path, capsys) -> None:
    # up's final evaluation runs eval into a log file: a bar there wrote a line per episode
    ckpt = make_checkpoint(tmp_path / "run", Config())
    argv = ["eval", "--checkpoint", str(ckpt), "--tests", "1", "--episodes", "2"]
    assert cli.main([*argv, "--set", "env.timeout_tics=40"]) == 0  # no --no-progress
    captured = capsys.readouterr()  # not a terminal
    assert "overall" in captured.out
    assert "eval sigma" not in captured.err and "ep/s" not in captured.err


@pytest.mark.timeout(120)
def test_eval_json_dash_puts_the_json_alone_on_stdout(tmp_path: Path, capsys) -> None:
    ckpt = make_checkpoint(tmp_path / "run", Config())
    argv = ["eval", "--checkpoint", str(ckpt), "--tests", "1", "--episodes", "2", "--json", "-"]
    assert cli.main([*argv, "--no-progress", "--set", "env.timeout_tics=40"]) == 0
    captured = capsys.readouterr()
    obj = json.loads(captured.out)  # nothing else there
    check_eval_json(obj)
    assert obj["overall"]["episodes"] == 2 and "overall" in captured.err  # the table, on stderr


@pytest.mark.timeout(180)
def test_eval_command_writes_json_matching_schema_plot_and_video(tmp_path: Path, capsys) -> None:
    ckpt = make_checkpoint(tmp_path / "run", Config())
    out_json, out_png, out_gif = tmp_path / "e.json", tmp_path / "e.png", tmp_path / "e.gif"
    argv = ["eval", "--checkpoint", str(ckpt), "--tests", "2", "--episodes", "3", "--noise-sigma", "50"]
    argv += ["--json", str(out_json), "--plot", str(out_png), "--video", str(out_gif), "--no-progress"]
    argv += ["--set", "env.timeout_tics=60", "--seed", "3"]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "overall" in printed and "±" in printed
    obj = json.loads(out_json.read_text())
    check_eval_json(obj)
    assert obj["model"] == "ncp" and obj["noise_sigma"] == 50.0 and obj["checkpoint"] == str(ckpt)
    assert obj["noise"] == {"sigma": 50, "width": 320, "height": 240, "format": "RGB24"}  # the paper's state
    assert len(obj["tests"]) == 2 and all(t["episodes"] == 3 for t in obj["tests"])
    assert obj["overall"]["episodes"] == 6 and len(obj["episodes"]) == 6
    assert all(t["mean_tics"] <= 60 for t in obj["tests"])
    assert out_png.stat().st_size > 10_000
    from PIL import GifImagePlugin, Image

    with Image.open(out_gif) as gif:
        assert isinstance(gif, GifImagePlugin.GifImageFile)
        frames = gif.n_frames
        assert gif.size == (640, 496)  # the noisy 320x240 paper-state frame, x2, plus the caption
    assert frames >= 40  # every tic of an episode (up to 60), not one frame per 4-tic step

    # the published JSON Schema (docs/eval.schema.json) accepts the real output and refuses what the
    # declaration refuses
    import jsonschema

    validator = jsonschema.Draft202012Validator(json.loads((REPO / "docs" / "eval.schema.json").read_text()))
    validator.validate(obj)
    assert all(s is not None for s in obj["spread"].values())  # two tests: a sample std each
    for broken, what in (
        ({k: v for k, v in obj.items() if k != "overall"}, r"eval\.overall: Field required"),
        ({**obj, "noise_sigma": "50"}, r"eval\.noise_sigma"),
        ({k: v for k, v in obj.items() if k != "noise"}, r"eval\.noise: Field required"),
        ({**obj, "tests": []}, r"eval\.tests: .*at least 1"),
        ({**obj, "tests": [{**obj["tests"][0], "success_rate": 1.5}]}, r"eval\.tests\.0\.success_rate"),
        ({**obj, "tests": [{**obj["tests"][0], "episodes": 2.5}]}, r"eval\.tests\.0\.episodes"),
    ):
        with pytest.raises(ValueError, match=what):
            check_eval_json(broken)
        assert not validator.is_valid(broken), what


@pytest.mark.skipif(not __import__("importlib").util.find_spec("imageio_ffmpeg"), reason="no imageio-ffmpeg")
@pytest.mark.timeout(120)
def test_eval_video_mp4(tmp_path: Path) -> None:
    import imageio.v3 as iio

    ckpt = make_checkpoint(tmp_path / "run", Config())
    out = tmp_path / "ep.mp4"
    argv = [
        "eval",
        "--checkpoint",
        str(ckpt),
        "--tests",
        "0",
        "--video",
        str(out),
        "--set",
        "env.timeout_tics=40",
    ]
    assert cli.main(argv) == 0
    video = iio.imread(out)
    assert video.shape[1:] == (496, 640, 3) and video.shape[0] >= 35


@pytest.mark.skipif(not __import__("importlib").util.find_spec("imageio_ffmpeg"), reason="no imageio-ffmpeg")
def test_mp4_video_frames_go_to_the_file_and_do_not_pile_up_in_memory(tmp_path: Path) -> None:
    """A long episode's frames (about 1 MB each at scale 4) are encoded as they come, not kept."""
    import tracemalloc

    import imageio.v3 as iio

    from services.experiments.video import VideoWriter

    frames, shape = 150, (496, 640, 3)  # kept, they would be 143 MB
    tracemalloc.start()
    try:
        writer = VideoWriter(tmp_path / "long.mp4")
        for i in range(frames):
            writer.append(np.full(shape, i % 256, dtype=np.uint8))
        writer.hold(5)
        writer.close()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert writer.frames == frames + 5
    assert peak < 30 * 2**20, f"peak {peak / 2**20:.0f} MiB traced while writing"
    assert iio.imread(tmp_path / "long.mp4").shape == (frames + 5, *shape)
    with pytest.raises(ValueError, match=r"must end in \.mp4 or \.gif"):
        VideoWriter(tmp_path / "x.avi")
    with pytest.raises(RuntimeError, match="already closed"):
        writer.append(np.zeros(shape, dtype=np.uint8))
    empty = VideoWriter(tmp_path / "empty.mp4")
    with pytest.raises(RuntimeError, match="no frames"):
        empty.close()
    broken = VideoWriter(tmp_path / "broken.mp4")  # a recording that failed half-way leaves no file
    broken.append(np.zeros(shape, dtype=np.uint8))
    broken.discard()
    assert not (tmp_path / "empty.mp4").exists() and not (tmp_path / "broken.mp4").exists()


@pytest.mark.timeout(120)
def test_sigterm_during_an_evaluation_closes_its_engines(tmp_path: Path) -> None:
    """SIGTERM stops `eval` like Ctrl-C (exit 143, the shell's status for SIGTERM), and its ViZDoom
    engine is closed by the evaluation's own cleanup, not left behind."""

    ckpt = make_checkpoint(tmp_path / "run", Config())
    procs = Procs(tmp_path / "logs")
    try:
        proc = procs.start("eval", "-m", "services.cli", "eval", "--checkpoint", str(ckpt), "--no-progress")

        def engines() -> list:
            return [p for p in tree(proc.pid)[1:] if "vizdoom" in p.name()]

        started = wait_for(engines, "eval's ViZDoom engine", 60, lambda: procs.log("eval"))
        time.sleep(3.0)  # past the engine's start (under a second): into the episodes, 150 of them
        assert proc.poll() is None, procs.log("eval")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 143, procs.log("eval")
        time.sleep(2.0)  # a parent's death is noticed by an orphaned engine only after tens of seconds
        assert not still_running(started), f"engines left running: {started}"
    finally:
        procs.stop_all()


def test_eval_refuses_a_bad_checkpoint(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "latest.pt"
    bad.write_bytes(b"not a checkpoint")
    assert cli.main(["eval", "--checkpoint", str(bad)]) == 2
    assert f"eval: {bad}:" in capsys.readouterr().err  # refused by common.learning.checkpoint, named
    assert cli.main(["eval"]) == 2


@pytest.mark.timeout(180)
def test_eval_over_zenoh_uses_the_live_learners_weights(tmp_path: Path, procs: Procs) -> None:
    endpoint = bus.free_tcp_endpoint()
    run_dir = tmp_path / "run"
    procs.start("router", "-m", "services.router", "--listen", endpoint)
    learner_args = ["--connect", endpoint, "--run", "live", "--run-dir", str(run_dir)]
    learner = procs.start("learner", "-m", "services.learner", *learner_args, "--set", "model.name=gru")
    cfg = load_config(None, ["net.run=live", f"net.connect={json.dumps([endpoint])}"], environ={})
    errors: list[str] = []

    def from_the_learner() -> sources.LoadedPolicy | None:
        assert learner.poll() is None, f"the learner exited\n{procs.logs()}"
        if "learner up:" not in procs.log("learner"):  # its weights queryable is declared by then
            return None
        try:
            return sources.from_live_learner(cfg, timeout_s=2.0)
        except Exception as exc:  # no router or learner yet, or no weights yet
            errors.append(repr(exc))
            return None

    loaded = wait_for(
        from_the_learner, "the live learner's weights", 90, lambda: f"{errors[-1:]}\n{procs.logs()}"
    )
    assert loaded.cfg.model.name == "gru" and loaded.source.startswith(f"zenoh:{endpoint}#live@v")
    out = tmp_path / "live.json"
    argv = ["eval", "--connect", endpoint, "--run", "live", "--tests", "1", "--episodes", "2"]
    argv += ["--json", str(out), "--no-progress", "--set", "env.timeout_tics=40"]
    assert cli.main(argv) == 0
    obj = json.loads(out.read_text())
    check_eval_json(obj)
    assert obj["model"] == "gru" and obj["checkpoint"].startswith("zenoh:")
    learner.terminate()
    learner.wait(60)  # it checkpoints on the way out: the weights it served
    saved = load_checkpoint(run_dir / "checkpoints" / "latest.pt")["model_state"]
    for k, v in loaded.model.state_dict().items():
        assert torch.equal(v, saved[k]), k


# --------------------------------------------------------------------------------------------- explain


@pytest.mark.timeout(180)
def test_explain_finds_all_three_cases_with_one_value_per_typed_neuron(tmp_path: Path) -> None:
    ckpt = make_checkpoint(tmp_path / "run", Config())
    out = tmp_path / "explain"
    argv = ["explain", "--checkpoint", str(ckpt), "--out", str(out), "--episodes", "4"]
    assert cli.main([*argv, "--set", "env.timeout_tics=120"]) == 0
    table = json.loads((out / "table4.json").read_text())
    wiring = make_wiring(Config().model)
    types = [wiring.get_type_of_neuron(i) for i in range(wiring.units)]
    assert [n["type"] for n in table["neurons"]] == types
    assert types.count("inter") == 12 and types.count("command") == 8 and types.count("motor") == 3
    assert set(table["cases"]) == {"left", "front", "right"}
    for case, sign in (("left", 1), ("front", 0), ("right", -1)):
        c = table["cases"][case]
        assert c["frames"] >= 1
        assert sorted(int(k) for k in c["potential"]) == list(range(23))
        assert all(math.isfinite(v) for v in c["potential"].values())
        bearing = c["mean_bearing_deg"]
        assert (abs(bearing) <= 2.5) if sign == 0 else (np.sign(bearing) == sign and abs(bearing) >= 8)
        for key in ("most_active", "most_selective"):
            marked = [types[i] for i in c[key]]
            assert marked.count("inter") == 3 and marked.count("command") == 2 and marked.count("motor") == 1
    # Selectivity: each case's deviation is its mean minus the mean of the three case means, so the
    # deviations of a neuron sum to 0 over the cases; the marked ones are the largest |deviation|.
    for i in range(23):
        total = sum(table["cases"][case]["deviation"][str(i)] for case in ("left", "front", "right"))
        assert abs(total) < 1e-5
    for c in table["cases"].values():
        for layer in ("inter", "command", "motor"):
            ids = [i for i, t in enumerate(types) if t == layer]
            marked = [i for i in c["most_selective"] if types[i] == layer]
            cut = min(abs(c["deviation"][str(i)]) for i in marked)
            assert all(abs(c["deviation"][str(i)]) <= cut + 1e-9 for i in set(ids) - set(marked))
    md = (out / "table4.md").read_text()
    assert md.count("\n| ") >= 23 and "**" in md
    assert md.index("mean Q move_left") < md.index("| 0 |")  # the decision rows come first
    for png in ("wiring.png", "traces.png", "frames.png"):
        assert (out / png).stat().st_size > 10_000


def test_explain_refuses_a_dense_head(tmp_path: Path, capsys) -> None:
    cfg = Config().model_copy(update={"model": Config().model.model_copy(update={"name": "gru"})})
    ckpt = make_checkpoint(tmp_path / "run", cfg)
    assert cli.main(["explain", "--checkpoint", str(ckpt), "--out", str(tmp_path / "x")]) == 2
    assert "wired recurrent head" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------- compare


@pytest.mark.timeout(420)
def test_compare_trains_through_up_evaluates_reports_and_resumes(tmp_path: Path) -> None:
    """Two models, one seed, 12 learner updates each of real `ncpdoom up` (at most 1.5 minutes); then a
    rerun skips it all."""
    out = tmp_path / "cmp"
    argv = ["compare", "--models", "ncp,gru", "--max-updates", "12", "--max-minutes", "1.5"]
    argv += ["--seeds", "1", "--out", str(out)]
    argv += ["--actors", "1", "--tests", "1", "--episodes", "3", "--set", "env.timeout_tics=100"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "services.cli", *argv]
    first = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=360)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    for m in ("ncp", "gru"):
        run = out / "runs" / f"{m}-s0"
        state = json.loads((run / "compare-run.json").read_text())
        assert state["done"] and state["budget_updates"] == 12 and state["trained_minutes"] <= 1.5
        assert "--set learn.seed=0 --set actor.seed=0" in state["command"]
        assert "--max-updates 12" in state["command"] and "--final-eval-tests 0" in state["command"]
        assert (run / "checkpoints" / "latest.pt").is_file() and (run / "episodes.csv").is_file()
        assert not (run / "final-eval.json").exists()  # compare evaluates itself
        for sigma in ("0", "50"):
            ev = json.loads((run / f"eval-sigma{sigma}.json").read_text())
            check_eval_json(ev)
            assert ev["checkpoint_counters"]["updates"] == 12
        assert ev["noise"]["format"] == "RGB24"  # sigma 50 on the paper's state
    report = (out / "report.md").read_text()
    assert (
        "## Verdict" in report and "scored highest" in report and "| ncp |" in report and "| gru |" in report
    )
    assert "12 learner updates, 1.5 wall minutes at most per seed" in report
    assert "ncp against each other head" in report  # the Welch table (no test with one seed: p –)
    assert "trainable parameters" in report.lower()
    for png in ("curves.png", "bars.png", "box.png"):
        assert (out / png).stat().st_size > 10_000
    mtime = (out / "runs" / "ncp-s0" / "eval-sigma50.json").stat().st_mtime
    started = time.monotonic()
    second = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "ncp-s0: skipped" in second.stdout and "gru-s0: skipped" in second.stdout
    assert (out / "runs" / "ncp-s0" / "eval-sigma50.json").stat().st_mtime == mtime
    assert time.monotonic() - started < 60


def test_compare_reports_the_scenario_its_runs_were_trained_on(tmp_path: Path, capsys) -> None:
    """Without --scenario, a folder's runs keep their own scenario; another one named is refused."""
    out = tmp_path / "cmp"
    trained = load_config(overrides=["env.scenario=defend_the_center"], environ={})
    for name in ("ncp-s0", "gru-s0"):
        (out / "runs" / name).mkdir(parents=True)
        trained.save(out / "runs" / name / "config.json")
    argv = ["compare", "--models", "ncp,gru", "--seeds", "1", "--max-minutes", "1", "--out", str(out)]
    assert cli.main([*argv, "--only-report"]) == 0
    assert (out / "report.md").read_text().startswith("# Model comparison on ViZDoom defend_the_center")
    capsys.readouterr()
    assert cli.main([*argv, "--only-report", "--scenario", "take_cover"]) == 2
    assert "were trained on defend_the_center, not take_cover" in capsys.readouterr().err
    assert cli.main([*argv, "--only-report", "--set", "env.scenario=take_cover"]) == 2  # the same refusal
    assert "were trained on defend_the_center, not take_cover" in capsys.readouterr().err


def test_compare_takes_runs_without_a_scenario_as_basic_s(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cmp"
    old = load_config(environ={}).to_dict()
    del old["env"]["scenario"]  # an older config.json names no scenario
    (out / "runs" / "ncp-s0").mkdir(parents=True)
    (out / "runs" / "ncp-s0" / "config.json").write_text(json.dumps(old))
    argv = ["compare", "--models", "ncp", "--seeds", "1", "--max-minutes", "1", "--out", str(out)]
    assert cli.main([*argv, "--only-report", "--scenario", "take_cover"]) == 2
    assert "were trained on basic, not take_cover" in capsys.readouterr().err


def test_compare_verdict_names_the_winner_and_ignores_unlearned_models_for_resilience() -> None:
    from services.experiments.report import seed_range, seeds_text, training_noise, verdict

    def runs(*pairs: tuple[float, float]) -> list[dict]:
        return [{"overall": {"success_rate": s, "mean_score": sc}} for s, sc in pairs]

    results = {
        "ncp": {"clean": runs((1.0, 72.0), (1.0, 70.0)), "noisy": runs((0.97, 40.0), (0.96, 44.0))},
        "lstm": {"clean": runs((1.0, 75.0), (1.0, 76.0)), "noisy": runs((1.0, 55.0), (1.0, 57.0))},
        # never learned: noise happens to make it score a little higher
        "rowwise": {"clean": runs((0.3, -230.0), (0.4, -228.0)), "noisy": runs((0.5, -170.0), (0.6, -160.0))},
    }
    text = "\n".join(verdict(results, 50.0))
    assert "**with noise sigma 50**: lstm scored highest (56.0 ± 1.4 over seeds)" in text  # sample std
    assert "ahead of ncp (42.0 ± 2.8); Welch's t-test: p 0.049, a significant gap at 0.05." in text
    assert "least affected of the models with clean success >= 0.9: lstm" in text
    assert "rowwise never learned the task clean" in text
    assert "ncp ranked 2 of 3 by mean score under noise" in text
    assert "significantly lower than lstm, which contradicts that claim for those heads." in text
    pair = {"ncp": {**results["ncp"], "noisy": runs((1.0, 55.0), (1.0, 57.0))}, "gru": results["ncp"]}
    two = "\n".join(verdict(pair, 50.0))  # two heads: no "lower than no head" for the empty side
    assert "it scored significantly higher than gru, which agrees with that claim." in two
    assert "no head" not in two
    even = "\n".join(verdict({"ncp": results["ncp"], "gru": results["ncp"]}, 50.0))
    assert "it showed no significant gap to any other head: with these seeds the data neither" in even
    alone = "\n".join(verdict({"ncp": results["ncp"]}, 50.0))
    assert "names no winner and cannot test the paper's claim" in alone and " won" not in alone
    assert "clean 71.0 ± 1.4, with noise sigma 50 42.0 ± 2.8 (a loss of 29.0 to noise)" in alone
    one = {m: {c: r[c][:1] for c in ("clean", "noisy")} for m, r in results.items()}  # one seed each
    single = "\n".join(verdict(one, 50.0))
    assert "**clean**: lstm scored highest (75.0, one seed), ahead of ncp (72.0); too few seeds" in single
    assert "over seeds" not in single
    assert (seed_range(range(1)), seed_range(range(3)), seed_range(range(2000, 2010))) == (
        "seed 0",
        "seeds 0..2",
        "seeds 2000..2009",
    )
    assert (seeds_text(1), seeds_text(2)) == ("1 seed", "2 seeds")
    # my_way_home's scores lie within [-0.21, 1]: one decimal would print every model as -0.1 ± 0.0
    small = {
        "ncp": {"clean": runs((0.02, -0.21), (0.03, -0.19)), "noisy": runs((0.02, -0.25), (0.02, -0.25))},
        "gru": {"clean": runs((0.05, -0.11), (0.06, -0.09)), "noisy": runs((0.05, -0.1), (0.07, -0.12))},
    }
    scaled = "\n".join(verdict(small, 50.0))
    assert (
        "**clean**: gru scored highest (-0.100 ± 0.014 over seeds), ahead of ncp (-0.200 ± 0.014)" in scaled
    )
    assert "Loss of mean score from clean to noisy: gru +0.010, ncp +0.050 (no model reached clean" in scaled
    assert "uniformly from [0, 60]" in training_noise({"noise_sigma": 0.0, "noise_sigma_max": 60.0})
    clean = {"noise_sigma": 0.0, "noise_sigma_max": 0.0}
    assert training_noise(clean) == "training on clean frames, rendered as 160x120 GRAY8"  # no frame_source
    assert training_noise({**clean, "frame_source": "paper"}).endswith(
        "rendered as the paper's state (320x240 RGB24, then gray)"
    )
    assert "paper's state" in training_noise({**clean, "noise_sigma_max": 60.0, "frame_source": "auto"})


def test_paper_report_tests_the_ncp_against_each_head_and_limits_its_verdict(tmp_path: Path) -> None:
    """The paper-condition report from eval files as `compare` leaves them: sample std, Welch's test,
    and a verdict that names only significant differences."""
    from services.experiments import paper_report

    def write_run(folder: str, name: str, clean: float, noisy: float, success: float = 1.0) -> None:
        run = tmp_path / folder / "runs" / name
        run.mkdir(parents=True)
        (run / "compare-run.json").write_text(json.dumps({"done": True, "trained_minutes": 2.0}))
        for sigma, score in (("0", clean), ("50", noisy)):
            steps = 10.0 if sigma == "0" else 20.0
            overall = {
                "episodes": 150,
                "success_rate": success,
                "mean_score": score,
                "mean_steps": steps,
                "mean_tics": 4 * steps,
            }
            ev = {"overall": overall, "checkpoint_counters": {"updates": 800}}
            (run / f"eval-sigma{sigma}.json").write_text(json.dumps(ev))

    for seed, (n, g, r) in enumerate(((40.0, 60.0, 41.0), (44.0, 62.0, 47.0), (42.0, 61.0, 44.0))):
        write_run("clean-train", f"ncp-s{seed}", 70.0 + seed, n)
        write_run("clean-train", f"gru-s{seed}", 74.0 + seed, g)
        write_run("clean-train", f"rnn-s{seed}", 73.0 + seed, r)
        write_run("clip-clean-train", f"ncp-s{seed}", 69.0 + seed, n + 1)
    write_run("clean-train", "lstm-s0", 75.0, 50.0)  # unfinished: no second evaluation
    (tmp_path / "clean-train" / "runs" / "lstm-s0" / "eval-sigma50.json").unlink()
    path = paper_report.build(tmp_path)
    text = path.read_text()
    assert "exactly 800 learner updates" in text
    assert "| ncp | 3 | 800 | 2.0 ± 0.0 | 1.000 ± 0.000 | 1.000 ± 0.000 | 71.0 ± 1.0 | 42.0 ± 2.0 |" in text
    assert "| lstm |" not in text  # only finished runs count
    verdict = next(line for line in text.splitlines() if line.startswith("**A. The paper's condition"))
    assert "rank 3 of 3" in verdict and "significantly lower than gru (p " in verdict
    assert "no significant difference from rnn (p 0.398)" in verdict
    assert "for the NCP), it lost significantly more than gru. " in verdict  # no "less than no head"
    assert "no head" not in verdict
    assert "contradict the paper's claim for this condition: gru was more noise-resilient" in verdict
    assert "clip minus softplus (Welch): score σ50 +1.0 (p 0.5" in text
    assert "No finished runs yet." in text  # condition B was not run here
    results = json.loads((tmp_path / "results.json").read_text())
    assert len(results["conditions"]["clean-train"]["gru"]) == 3
    assert (tmp_path / "scores.png").stat().st_size > 10_000
