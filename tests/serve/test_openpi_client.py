"""`ecovla serve` driven by openpi's real client (`openpi_client.WebsocketClientPolicy`),
the way openpi's LIBERO example drives a policy server."""

import json
import subprocess
import threading
import time

import msgpack
import numpy as np
import pytest
import websockets.sync.client as ws_client
from openpi_client import msgpack_numpy
from PIL import Image

from conftest import ROOT, demo_config, ecovla_bin

PROMPT = "pick up the black bowl between the plate and the ramekin and place it on the plate"


def libero_frames(n, seed):
    """n LIBERO-shaped observations (smooth images, so EAP sees a scene, not noise)."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (224, 224, 3)).astype(np.float32)
    frames = []
    for t in range(n):
        shift = np.roll(base, 3 * t, axis=1)
        img = np.clip(shift * 0.9 + 10 * t, 0, 255).astype(np.uint8)
        wrist = np.clip(np.roll(base, -2 * t, axis=0), 0, 255).astype(np.uint8)
        state = rng.normal(size=8).astype(np.float32).astype(np.float64)
        frames.append(
            {
                "observation/image": img,
                "observation/wrist_image": wrist,
                "observation/state": state,
                "prompt": PROMPT,
            }
        )
    return frames


def test_healthz_metadata_and_twenty_libero_requests(serve):
    import urllib.request

    s = serve(demo_config("openvla-oft-demo.toml"))
    body = urllib.request.urlopen(f"http://{s.host}:{s.port}/healthz", timeout=10).read()
    assert body == b"OK\n"
    client = s.client()
    meta = client.get_server_metadata()
    assert meta["adapter"] == "openvla-oft"
    assert (meta["action_horizon"], meta["action_dim"]) == (8, 7)
    assert meta["observation_keys"]["images"] == ["observation/image", "observation/wrist_image"]
    assert meta["ecovla_version"]
    triggered = 0
    for t, obs in enumerate(libero_frames(20, seed=1)):
        out = client.infer(obs)
        actions = out["actions"]
        assert actions.shape == (8, 7) and actions.dtype == np.float32
        assert np.isfinite(actions).all()
        assert out["policy_timing"]["infer_ms"] > 0
        assert out["server_timing"]["infer_ms"] >= out["policy_timing"]["infer_ms"]
        assert ("prev_total_ms" in out["server_timing"]) == (t > 0)
        triggered += out["ecovla"]["triggered"]
    assert 1 <= triggered < 20, "EAP triggered on some steps and ran sparse on the others"
    code, _, err = s.stop()
    assert code == 0, err
    record = json.loads((s.json.parent / "run.client1.json").read_text())
    assert len(record["steps"]) == 20 and record["summary"]["triggers"] == triggered


def test_same_actions_as_ecovla_run_on_the_same_frames(serve, tmp_path):
    frames = libero_frames(12, seed=2)
    ep = tmp_path / "episode"
    for cam, key in (("third_person", "observation/image"), ("wrist", "observation/wrist_image")):
        (ep / cam).mkdir(parents=True)
        for t, f in enumerate(frames):
            Image.fromarray(f[key]).save(ep / cam / f"{t:04d}.png")
    (ep / "episode.json").write_text(
        json.dumps(
            {
                "prompt": PROMPT,
                "cameras": ["third_person", "wrist"],
                "states": [f["observation/state"].astype(np.float32).tolist() for f in frames],
            }
        )
    )
    run_json = tmp_path / "run.json"
    subprocess.run(
        [ecovla_bin(), "run", "--config", str(ROOT / "configs/openvla-oft-demo.toml"),
         "--episode", str(ep), "--json", str(run_json)],
        check=True, capture_output=True, timeout=300,
    )
    expected = json.loads(run_json.read_text())["actions"]
    s = serve(demo_config("openvla-oft-demo.toml"))
    client = s.client()
    for t, f in enumerate(frames):
        got = client.infer(f)["actions"]
        np.testing.assert_array_equal(got.reshape(-1), np.array(expected[t], dtype=np.float32))


def test_two_concurrent_clients_keep_independent_eap_state(serve):
    a_frames, b_frames = libero_frames(10, seed=3), libero_frames(10, seed=4)
    s = serve(demo_config("openvla-oft-demo.toml"))
    solo = s.client()
    alone = [solo.infer(f)["actions"] for f in a_frames]
    a, b = s.client(), s.client()
    for fa, fb, want in zip(a_frames, b_frames, alone):
        got = a.infer(fa)["actions"]
        b.infer(fb)
        np.testing.assert_array_equal(got, want)
    # And truly at once: two threads.
    results = {}

    def drive(name, frames):
        c = s.client()
        results[name] = [c.infer(f)["actions"] for f in frames]

    threads = [threading.Thread(target=drive, args=(n, f)) for n, f in (("a", a_frames), ("b", b_frames))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=300)
    for got, want in zip(results["a"], alone):
        np.testing.assert_array_equal(got, want)


def test_a_malformed_request_fails_that_client_only(serve):
    s = serve(demo_config("openvla-oft-demo.toml"))
    good, bad = s.client(), s.client()
    frame = libero_frames(1, seed=5)[0]
    good.infer(frame)
    broken = dict(frame)
    broken["observation/image"] = np.zeros((224, 224), dtype=np.uint8)
    with pytest.raises(RuntimeError, match="observation/image"):
        bad.infer(broken)
    missing = {k: v for k, v in frame.items() if k != "prompt"}
    with pytest.raises(Exception):
        bad.infer(missing)  # the connection was closed with 1011
    c3 = s.client()
    with pytest.raises(RuntimeError, match="missing key `prompt`"):
        c3.infer(missing)
    # A frame that is not msgpack, and a text frame, straight over a websocket.
    for payload in (b"\xc1\xc1\xc1", "hello"):
        with ws_client.connect(f"ws://{s.host}:{s.port}", compression=None, max_size=None) as raw:
            raw.recv()  # metadata
            raw.send(payload)
            reply = raw.recv()
            assert isinstance(reply, str) and reply
            with pytest.raises(Exception):
                raw.recv()
            assert raw.close_code == 1011
    assert good.infer(frame)["actions"].shape == (8, 7), "the first client is still served"


def test_an_oversized_request_is_refused_for_that_client(serve):
    s = serve(demo_config("openvla-oft-demo.toml", "[serve]\nmax_message_mib = 1\n"))
    frame = libero_frames(1, seed=6)[0]
    big = dict(frame)
    big["observation/image"] = np.zeros((1024, 1024, 3), dtype=np.uint8)
    c = s.client()
    with pytest.raises(Exception):
        c.infer(big)
    assert s.client().infer(frame)["actions"].shape == (8, 7)


def test_a_client_that_disconnects_mid_inference(serve):
    s = serve(demo_config("openvla-oft-demo.toml", "[serve]\ntest_inference_delay_s = 2.0\n"))
    frame = libero_frames(1, seed=7)[0]
    raw = ws_client.connect(f"ws://{s.host}:{s.port}", compression=None, max_size=None)
    raw.recv()
    raw.send(msgpack_numpy.Packer().pack(frame))
    raw.close()
    c = s.client()
    out = c.infer(frame)
    assert out["actions"].shape == (8, 7)
    assert s.proc.poll() is None


def test_a_one_camera_model_and_the_ensemble(serve):
    s = serve(demo_config("cogact-demo.toml"))
    c = s.client()
    meta = c.get_server_metadata()
    assert meta["cameras"] == 1 and meta["observation_keys"]["images"] == ["observation/image"]
    assert (meta["action_horizon"], meta["action_dim"]) == (1, 7)
    for f in libero_frames(3, seed=8):
        assert c.infer(f)["actions"].shape == (1, 7)


def test_sigterm_stops_cleanly_and_writes_the_records(serve):
    s = serve(demo_config("openvla-oft-demo.toml"))
    c = s.client()
    for f in libero_frames(2, seed=9):
        c.infer(f)
    code, out, err = s.stop()
    assert code == 0, err
    assert "run record" in out
    rec = json.loads((s.json.parent / "run.client1.json").read_text())
    assert len(rec["steps"]) == 2 and len(rec["actions"]) == 2


@pytest.mark.slow
def test_an_inference_past_the_keepalive_window_survives(serve):
    # The client pings every 20 s and drops the connection 20 s after an unanswered ping:
    # a 46 s inference only survives if the socket is read meanwhile.
    s = serve(demo_config("openvla-oft-demo.toml", "[serve]\ntest_inference_delay_s = 46.0\n"))
    c = s.client()
    t0 = time.monotonic()
    out = c.infer(libero_frames(1, seed=10)[0])
    assert time.monotonic() - t0 >= 46
    assert out["actions"].shape == (8, 7)
