"""A closed loop in a real simulator: gym-aloha's MuJoCo ALOHA (AlohaTransferCube-v0)
through `examples/aloha-sim/main.py` (ecovla's runner after openpi's
`examples/aloha_sim/`) against `ecovla serve` with a π0.5-shaped demo sized for ALOHA.
The random-weight model does not solve the task; the loop must run, with its latency and
trigger rate reported. Skipped without gym-aloha unless ECOVLA_REQUIRE_SIM=1 (CI)."""

import json
import os
import subprocess
import sys

import pytest

from conftest import ROOT

STEPS = 40
HORIZON = 10


def test_aloha_transfer_cube_closed_loop(serve, tmp_path):
    if os.environ.get("ECOVLA_REQUIRE_SIM") != "1":
        pytest.importorskip("gym_aloha")
    s = serve((ROOT / "examples/aloha-sim/pi05-aloha-demo.toml").read_text())
    out = tmp_path / "summary.json"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    run = subprocess.run(
        [sys.executable, str(ROOT / "examples/aloha-sim/main.py"), "--host", s.host,
         "--port", str(s.port), "--steps", str(STEPS), "--action-horizon", str(HORIZON),
         "--json", str(out)],
        capture_output=True, text=True, timeout=600, env=env,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    print(run.stdout)
    summary = json.loads(out.read_text())
    assert summary["env_steps"] >= STEPS
    assert summary["policy_calls"] == -(-summary["env_steps"] // HORIZON)
    assert summary["infer_ms_median"] > 0
    # Step 0 always re-prunes; with the demo's window of 8 some later calls run sparse.
    assert 0 < summary["trigger_rate"] <= 1
    # The random weights' chunks jump across the joint ranges; where MuJoCo gives up the
    # runner resets the arms and says so (which steps depends on the machine's rounding).
    assert all(0 < s <= summary["env_steps"] for s in summary["physics_resets"])
    code, _, err = s.stop()
    assert code == 0, err
    record = json.loads((s.json.parent / "run.client1.json").read_text())
    assert len(record["steps"]) == summary["policy_calls"]
    assert all(len(a) == 50 * 14 for a in record["actions"]), "[50, 14] chunks"
