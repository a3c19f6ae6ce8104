#!/usr/bin/env python3
"""ALOHA in MuJoCo (gym-aloha's AlohaTransferCube-v0) in a closed loop with a policy served
over openpi's websocket protocol — ecovla's own runner, written after openpi's
`examples/aloha_sim/` (`main.py`, `env.py`): the same environment wrapper, the same
observation (`state` = `agent_pos`, `images.cam_high` = the top camera, padded-resized to
224 and sent CHW uint8, no prompt), openpi-client's `ActionChunkBroker` executing
`--action-horizon` actions of each chunk, and its `Runtime` loop — bounded by `--steps`.

    ecovla serve --config examples/aloha-sim/pi05-aloha-demo.toml --port 8000 &
    MUJOCO_GL=egl python examples/aloha-sim/main.py --port 8000 --steps 60

It prints one line per policy call and a summary (inference latency, EAP trigger rate,
episode reward, the env steps after which MuJoCo's state became invalid and the arms were
reset) and exits non-zero if the loop did not run. Needs `gym-aloha`,
`openpi-client` and `typing_extensions` from PyPI, and an OpenGL for MuJoCo's renderer
(`MUJOCO_GL=egl` with Mesa's libEGL, or `osmesa`).
"""

import argparse
import json
import os
import statistics
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gym_aloha  # noqa: F401,E402  (registers gym_aloha/*)
import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
from dm_control.rl.control import PhysicsError  # noqa: E402  (gym-aloha runs on dm_control)
from openpi_client import action_chunk_broker, image_tools  # noqa: E402
from openpi_client import websocket_client_policy as _websocket_client_policy  # noqa: E402
from openpi_client.runtime import environment as _environment  # noqa: E402
from openpi_client.runtime import runtime as _runtime  # noqa: E402
from openpi_client.runtime import subscriber as _subscriber  # noqa: E402
from openpi_client.runtime.agents import policy_agent as _policy_agent  # noqa: E402


class AlohaSimEnvironment(_environment.Environment):
    """gym-aloha as openpi's ALOHA client sees it."""

    def __init__(self, task, seed):
        np.random.seed(seed)
        self._rng = np.random.default_rng(seed)
        self._gym = gymnasium.make(task, obs_type="pixels_agent_pos")
        self._last_obs = None
        self._done = True
        self.reward = 0.0
        self.steps = 0
        # Env steps after which MuJoCo reported an invalid state (see apply_action).
        self.physics_resets = []

    def reset(self):
        self._last_obs = self._convert(self._reset_sim())
        self._done = False
        self.reward = 0.0

    def _reset_sim(self):
        gym_obs, _ = self._gym.reset(seed=int(self._rng.integers(2**32 - 1)))
        return gym_obs

    def is_episode_complete(self):
        return self._done

    def get_observation(self):
        if self._last_obs is None:
            raise RuntimeError("reset() first")
        return self._last_obs

    def apply_action(self, action):
        self.steps += 1
        try:
            gym_obs, reward, terminated, truncated, _ = self._gym.step(action["actions"])
        except PhysicsError as e:
            # Joint targets that jump across their range from one 20 ms step to the next (a
            # random-weight demo's chunks do) can drive MuJoCo's accelerations past what it
            # integrates. Said loudly, counted in the summary, and the arms start over from a
            # new initial state, so the loop keeps its --steps.
            print(f"env step {self.steps}: the simulation became invalid ({e}); reset", flush=True)
            self.physics_resets.append(self.steps)
            gym_obs, reward, terminated, truncated = self._reset_sim(), 0.0, False, False
        self._last_obs = self._convert(gym_obs)
        self._done = terminated or truncated
        self.reward = max(self.reward, reward)

    @staticmethod
    def _convert(gym_obs):
        img = gym_obs["pixels"]["top"]
        img = image_tools.convert_to_uint8(image_tools.resize_with_pad(img, 224, 224))
        return {"state": gym_obs["agent_pos"], "images": {"cam_high": np.transpose(img, (2, 0, 1))}}


class LoopStats(_subscriber.Subscriber):
    """Counts the environment steps and, per policy call (a new `ecovla.step`), the
    server's inference time and whether EAP re-pruned."""

    def __init__(self):
        self.env_steps = 0
        self.calls = []

    def on_episode_start(self):
        pass

    def on_step(self, observation, action):
        self.env_steps += 1
        info = action.get("ecovla", {})
        step = info.get("step")
        if step is not None and (not self.calls or self.calls[-1]["step"] != step):
            call = {
                "step": step,
                "infer_ms": action["server_timing"]["infer_ms"],
                "triggered": bool(info.get("triggered")),
                "kept_fraction": info.get("kept_fraction"),
            }
            self.calls.append(call)
            print(
                f"policy call {len(self.calls)}: {call['infer_ms']:.1f} ms, "
                f"{'dense (pattern update)' if call['triggered'] else 'sparse'}, "
                f"kept {call['kept_fraction']:.2f}",
                flush=True,
            )

    def on_episode_end(self):
        pass


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--task", default="gym_aloha/AlohaTransferCube-v0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--action-horizon", type=int, default=10)
    ap.add_argument("--steps", type=int, default=60, help="environment steps (0: the whole episode)")
    ap.add_argument("--json", help="write the summary here")
    args = ap.parse_args()

    policy = _websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port)
    print("server metadata:", json.dumps(policy.get_server_metadata(), default=str), flush=True)
    env = AlohaSimEnvironment(args.task, args.seed)
    stats = LoopStats()
    runtime = _runtime.Runtime(
        environment=env,
        agent=_policy_agent.PolicyAgent(
            policy=action_chunk_broker.ActionChunkBroker(policy=policy, action_horizon=args.action_horizon)
        ),
        subscribers=[stats],
        max_hz=50,
        num_episodes=1,
        max_episode_steps=args.steps,
    )
    t0 = time.monotonic()
    runtime.run()
    wall = time.monotonic() - t0
    lat = [c["infer_ms"] for c in stats.calls]
    summary = {
        "task": args.task,
        "env_steps": stats.env_steps,
        "policy_calls": len(stats.calls),
        "infer_ms_median": statistics.median(lat) if lat else None,
        "infer_ms_max": max(lat) if lat else None,
        "trigger_rate": (sum(c["triggered"] for c in stats.calls) / len(stats.calls)) if stats.calls else None,
        "episode_reward": float(env.reward),
        "physics_resets": env.physics_resets,
        "wall_s": wall,
    }
    print("summary:", json.dumps(summary), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=2)
    expected_calls = -(-stats.env_steps // args.action_horizon)
    if stats.env_steps == 0 or len(stats.calls) != expected_calls:
        print(f"the loop did not run as expected ({len(stats.calls)} calls for {stats.env_steps} steps)")
        sys.exit(1)


if __name__ == "__main__":
    main()
