"""Starts a real `cybo up` (all ports ephemeral, store in a temp dir) for the tests.

The binary is $CYBO_BIN (default: target/debug/cybo of this repository)."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import time

import pytest

REPO = pathlib.Path(__file__).resolve().parents[3]


def cybo_bin() -> str:
    return os.environ.get("CYBO_BIN", str(REPO / "target" / "debug" / "cybo"))


class Up:
    """One `cybo up` process and its addresses."""

    def __init__(self, workdir: pathlib.Path):
        self.workdir = workdir
        self.proc = None
        self.http = ""
        self.grpc = ""

    def config(self) -> pathlib.Path:
        path = self.workdir / "cybo.toml"
        any_port = '"127.0.0.1:0"'
        text = "[server]\ndrain_timeout_ms = 1000\n"
        text += f"[agent]\nlisten = {any_port}\nhttp_listen = {any_port}\n"
        text += f'store = "{self.workdir / "agent.sqlite3"}"\nepisodes_dir = "{self.workdir / "episodes"}"\n'
        for s in ("planner", "grounding", "supervisor", "execution", "bridge"):
            text += f"[{s}]\nlisten = {any_port}\n"
        path.write_text(text)
        return path

    def start(self) -> "Up":
        env = {k: v for k, v in os.environ.items() if not k.startswith("CYBO_")}
        env["CYBO_LOG"] = "warn"
        self.proc = subprocess.Popen(
            [cybo_bin(), "up", "--config", str(self.config())],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=env,
        )
        deadline = time.monotonic() + 60
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            parts = line.split()
            if len(parts) >= 2 and parts[0] == "agent":
                self.grpc = parts[1]
            elif len(parts) >= 2 and parts[0] == "agent-http":
                self.http = "http://" + parts[1]
            if line.startswith("all six services up") or time.monotonic() > deadline:
                break
        if not (self.http and self.grpc):
            self.kill()
            raise RuntimeError("cybo up printed no agent addresses")
        return self

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(timeout=30)

    def stop(self) -> None:
        self.kill(signal.SIGTERM)


@pytest.fixture()
def up(tmp_path):
    u = Up(tmp_path).start()
    yield u
    u.kill()
