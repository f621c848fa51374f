"""A real foodvol server for the browser tests: uvicorn in a subprocess on a free port, with
its own data dir (SQLite and blobs), fed through the real API with simulated captures.

    LiveServer(tmp_dir)          start(), stop(), url, token(role, study)
    Study                        the ids and captures a study was seeded with
    seed(server, study, ...)     post a study's captures as its phone would
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import numpy as np

from client_sim.client import post_capture
from client_sim.generate import SimCapture, encode_depth, make_capture
from client_sim.meals import make_meal
from server.auth import create_token
from server.db.session import make_engine, make_session_factory

ROOT = Path(__file__).resolve().parents[3]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    def __init__(self, tmp_dir: Path, time_zone: str = "Europe/Berlin") -> None:
        self.data_dir = tmp_dir / "data"
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.time_zone = time_zone
        self.log = tmp_dir / "server.log"
        self._proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 60.0) -> None:
        env = {
            **os.environ,
            "FOODVOL_DATA_DIR": str(self.data_dir),
            "FOODVOL_MODEL_PATH": str(self.data_dir / "no-model.onnx"),  # masks are supplied
            "FOODVOL_STUDY_TIMEZONE": self.time_zone,
        }
        env.pop("FOODVOL_DATABASE_URL", None)
        cmd = [sys.executable, "-m", "uvicorn", "--factory", "server.app:create_app", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), "--log-level", "warning"]
        self._out = open(self.log, "wb")
        self._proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self._out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise RuntimeError(f"the server exited with {self._proc.returncode}:\n{self.log.read_text()}")
            try:
                if httpx.get(f"{self.url}/v1/health", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        else:
            self.stop()
            raise RuntimeError(f"the server did not answer within {timeout_s} s:\n{self.log.read_text()}")
        self._sessions = make_session_factory(make_engine(f"sqlite:///{(self.data_dir / 'foodvol.sqlite3').resolve()}"))

    def token(self, role: str, study: str | None = None, device: str | None = None) -> str:
        with self._sessions() as session:
            return create_token(session, role, study_id=study, device_id=device)

    def stop(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self._proc is not None:
            self._out.close()


@dataclass
class Study:
    study_id: str
    participant: str
    other_participant: str
    meals: list[str] = field(default_factory=list)
    captures: dict[str, str] = field(default_factory=dict)  # name -> capture pk
    researcher: str = ""
    device: str = ""


def _at(capture: SimCapture, when: datetime, **update) -> SimCapture:
    capture.metadata = capture.metadata.model_copy(update={"captured_at": when, **update})
    return capture


def _without_depth(capture: SimCapture) -> SimCapture:
    """The same capture with every depth pixel 0 (the sensor was off): the pipeline fails it."""
    d = capture.metadata.depth
    name, _, ctype = capture.files["depth"]
    capture.files["depth"] = (name, encode_depth(np.zeros((d.height, d.width)), d.encoding, d.scale_m), ctype)
    return capture


def seed(server: LiveServer, study: Study, seed: int, days: list[datetime], *, extras: bool = True) -> Study:
    """One meal (before + after) per day in `days` for study.participant; with extras also a
    single capture of the other participant and one that fails (no depth)."""
    rng = np.random.default_rng(seed)
    study.device = server.token("device", study.study_id, f"phone-{study.study_id}")
    study.researcher = server.token("researcher", study.study_id)
    common = {"device_id": f"phone-{study.study_id}", "study_id": study.study_id, "with_masks": True}
    with httpx.Client(base_url=server.url, timeout=120) as http:

        def post(name: str, capture: SimCapture) -> None:
            r = post_capture(http, capture, study.device)
            assert r.status_code == 201, r.text
            study.captures[name] = r.json()["id"]

        for k, day in enumerate(days):
            meal = make_meal(
                rng,
                ["rice", "brownie"],
                [0.6, 0.3],
                participant_id=study.participant,
                meal_id=f"{study.study_id}-meal-{k}",
                **common,
            )
            post(f"before-{k}", _at(meal.before, day))
            post(f"after-{k}", _at(meal.after, day + timedelta(minutes=25)))
            study.meals.append(meal.meal_id)
        if extras:
            last = days[-1] + timedelta(hours=5)
            single = make_capture(rng, foods=["chicken_breast"], participant_id=study.other_participant, **common)
            post("single", _at(single, last))
            broken = make_capture(rng, foods=["rice"], participant_id=study.other_participant, **common)
            post("failed", _at(_without_depth(broken), last + timedelta(hours=1)))
    return study


def utc(*args) -> datetime:
    return datetime(*args, tzinfo=UTC)
