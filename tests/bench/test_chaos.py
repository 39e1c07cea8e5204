"""The chaos soak, 5 minutes of it: ``ncpdoom bench chaos --quick`` (services/bench/chaos.py) runs
``ncpdoom up`` with an actor in a network namespace of its own and injects, on a seeded schedule, a
SIGKILL of a random service, a 30 s partition of that actor's link, a step of the monitor's wall clock
and a damaged ``latest.pt`` met by the restarted learner; every check of its report must hold.

The partition needs root and ``ip netns`` (as tests/system/test_deploy.py's veth test does); without them the
soak skips that one fault and says why, and this test checks that it said so. ``NCPDOOM_CHAOS_JSON=FILE``
keeps the report (docs/reliability/report.py renders such a file into docs/reliability.md).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from processes import REPO, assert_all_gone, child_env, new_tag

MINUTES = 5.0
SEED = 0


def test_a_five_minute_soak_passes_every_check(tmp_path: Path) -> None:
    out = tmp_path / "chaos.json"
    tag = new_tag()
    argv = [sys.executable, "-m", "services.bench", "chaos", "--quick", "--max-minutes", str(MINUTES)]
    argv += ["--schedule-seed", str(SEED), "--run-dir", str(tmp_path / "run"), "--json", str(out)]
    log = tmp_path / "bench.log"
    with log.open("wb") as f:
        done = subprocess.run(
            argv,
            cwd=REPO,
            env=child_env(tag),
            stdin=subprocess.DEVNULL,
            stdout=f,
            stderr=subprocess.STDOUT,
            timeout=60 * (MINUTES + 8),
        )
    text = log.read_text(errors="replace")
    try:
        assert done.returncode == 0 and out.is_file(), text[-6000:]
        report = json.loads(out.read_text())
        kinds = {f["kind"] for f in report["faults"]}
        if report["partition"]["possible"]:
            assert "partition" in kinds
        else:  # no root, no `ip`, or no network namespaces here: the report says why it was skipped
            assert "partition" not in kinds and report["partition"]["why_not"], report["partition"]
        assert {"kill", "clock", "corrupt"} <= kinds, report["faults"]
        for f in report["faults"]:
            if f["kind"] == "clock":  # the step took effect: the summaries' time moved with it
                assert f["summary_time_shift_s"] is not None
                assert abs(f["summary_time_shift_s"] - f["offset_s"]) < 30, f
        failed = {k: v["detail"] for k, v in report["checks"].items() if not v["ok"] and v["required"]}
        bad = [f for f in report["faults"] if not f["ok"]]
        assert not failed and not bad and report["passed"], (failed, bad, text[-4000:])
    finally:
        dest = os.environ.get("NCPDOOM_CHAOS_JSON")
        if dest and out.is_file():
            shutil.copy(out, dest)
        assert_all_gone([], str(tmp_path / "run"), tag=tag, grace_s=30)
