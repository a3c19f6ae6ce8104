"""Starts `ecovla serve` for the suite: a real process on a free loopback port, driven by
the real `openpi_client.WebsocketClientPolicy`.

The binary is `$ECOVLA_BIN`, else the workspace's `target/debug/ecovla` (what
`cargo test --workspace` builds), else `target/release/ecovla`.
"""

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def ecovla_bin():
    env = os.environ.get("ECOVLA_BIN")
    if env:
        return env
    for profile in ("debug", "release"):
        p = ROOT / "target" / profile / "ecovla"
        if p.exists():
            return str(p)
    pytest.fail("no ecovla binary: build it (cargo build -p ecovla-cli) or set ECOVLA_BIN")


class Server:
    """One `ecovla serve` process; `stop()` sends SIGTERM and returns its output."""

    def __init__(self, config_text, tmp_path, json=True):
        self.dir = tmp_path
        tmp_path.mkdir(parents=True, exist_ok=True)
        self.config = tmp_path / "serve.toml"
        self.config.write_text(config_text)
        self.json = tmp_path / "records" / "run.json" if json else None
        args = [ecovla_bin(), "serve", "--config", str(self.config), "--port", "0"]
        if self.json:
            self.json.parent.mkdir()
            args += ["--json", str(self.json)]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        m = re.search(r"ws://([\d.]+):(\d+)", line)
        if not m:
            out, err = self.proc.communicate(timeout=10)
            raise RuntimeError(f"ecovla serve did not start: {line}{out}{err}")
        self.host, self.port = m.group(1), int(m.group(2))

    def client(self):
        from openpi_client import websocket_client_policy

        return websocket_client_policy.WebsocketClientPolicy(host=self.host, port=self.port)

    def stop(self):
        self.proc.terminate()
        out, err = self.proc.communicate(timeout=30)
        return self.proc.returncode, out, err


def demo_config(name, extra=""):
    return (ROOT / "configs" / name).read_text() + "\n" + extra


@pytest.fixture
def serve(tmp_path):
    servers = []

    def start(config_text, json=True):
        s = Server(config_text, tmp_path / f"server{len(servers)}", json=json)
        servers.append(s)
        return s

    yield start
    for s in servers:
        if s.proc.poll() is None:
            s.proc.kill()
            s.proc.wait()


sys.path.insert(0, str(Path(__file__).parent))
