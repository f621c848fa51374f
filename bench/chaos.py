"""Chaos: SIGKILL the server (and the workers) again and again during a stream of uploads whose
clients retry, then count what survived:

    python -m bench.chaos [--captures 40] [--clients 3] [--kill-every 0.5,3] [--mode inline|workers|both]
                          [--database-url URL]

inline   the embedded default: the server measures each capture before answering; it is killed
workers  the server stores and answers 202, two `foodvol worker` processes measure; the server
         and the workers are killed in turn

Each client posts its captures one after another, retrying the same bytes (same capture_id)
after a refused connection, a cut-off response or a 5xx, and until it gets 201 (inline) or any
2xx (workers). When the stream ends the killing stops, the processes run until every capture
settles, and everything is stopped. Printed: captures a client got a 2xx for (acknowledged),
done, failed, stuck (acknowledged but not done, or left queued/processing), processed twice
(more than one result version), orphan blobs (stored, named by no row) and missing blobs
(named, not stored), with the kills, the machine and the settings.

Leases are short here (FOODVOL_LEASE_S=3, reclaim every second, orphan grace 5 s) so that the
run is minutes, not hours; the mechanisms are those of the defaults.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
from sqlalchemy import func, select

from bench.machine import describe
from server.auth import create_token
from server.blob_gc import sweep_orphans
from server.blobs import LocalBlobStore
from server.db.models import Capture, CaptureBlob, Result, ResultArtefact
from server.db.session import make_engine, make_session_factory, migrate
from tests.server.synthetic import make_box_capture

ROOT = Path(__file__).resolve().parents[1]
DEVICE = "chaos-phone"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """The server and worker processes of one run, started, killed and restarted."""

    def __init__(self, data_dir: Path, database_url: str | None, mode: str) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.mode = mode
        self.env = {
            **os.environ,
            "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
            "FOODVOL_DATA_DIR": str(data_dir),
            "FOODVOL_MODEL_PATH": str(data_dir / "no-model.onnx"),  # captures carry their masks
            "FOODVOL_PROCESS_INLINE": "true" if mode == "inline" else "false",
            "FOODVOL_LEASE_S": "3",
            "FOODVOL_RECLAIM_INTERVAL_S": "1",
            "FOODVOL_BLOB_GC_GRACE_S": "5",
            "FOODVOL_BLOB_GC_INTERVAL_S": "1",
        }
        if database_url:
            self.env["FOODVOL_DATABASE_URL"] = database_url
        self.server: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen | None] = [None, None] if mode == "workers" else []
        self.started_at: dict[int, float] = {}
        self.start_s = 0.0  # how long a process takes to start here (measured on the first start)
        self.kills = {"server": 0, "worker": 0}
        self.log = open(data_dir / "processes.log", "ab")  # noqa: SIM115  (open for the run)

    def _spawn(self, *args: str) -> subprocess.Popen:
        p = subprocess.Popen(
            [sys.executable, "-m", "server.cli", *args], env=self.env, cwd=ROOT, stdout=self.log, stderr=self.log
        )
        self.started_at[p.pid] = time.monotonic()
        return p

    def start_server(self) -> None:
        self.server = self._spawn("serve", "--port", str(self.port), "--log-level", "warning")

    def start_worker(self, k: int) -> None:
        self.workers[k] = self._spawn("worker", "--poll-s", "0.2")

    def start(self) -> None:
        t0 = time.monotonic()
        self.start_server()
        for k in range(len(self.workers)):
            self.start_worker(k)
        self.wait_ready()
        self.start_s = time.monotonic() - t0

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/v1/health", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"the server did not come up; see {self.log.name}")

    def kill_one(self, rng: random.Random) -> None:
        """SIGKILL the server or a worker that has had time to start (else it would never
        work at all), and start it again."""
        ready = [k for k, w in enumerate(self.workers) if time.monotonic() - self.started_at[w.pid] > self.start_s]
        if ready and rng.random() < 0.7:
            k = rng.choice(ready)
            self.workers[k].send_signal(signal.SIGKILL)
            self.workers[k].wait()
            self.kills["worker"] += 1
            self.start_worker(k)
        else:
            self.server.send_signal(signal.SIGKILL)
            self.server.wait()
            self.kills["server"] += 1
            self.start_server()

    def stop(self) -> None:
        for p in [self.server, *self.workers]:
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in [self.server, *self.workers]:
            if p is not None:
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        self.log.close()


def _client(cluster: Cluster, token: str, captures: list, acked: dict, attempts: list, stop_at: float) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    final = (201,) if cluster.mode == "inline" else (201, 202)
    with httpx.Client(base_url=cluster.url, timeout=30) as http:
        for cap in captures:
            while time.monotonic() < stop_at:
                attempts.append(1)
                try:
                    r = http.post("/v1/captures", files=cap.multipart(), headers=headers)
                except httpx.HTTPError:  # refused, reset, cut off mid-response: retry the same bytes
                    time.sleep(0.2)
                    continue
                if 200 <= r.status_code < 300:
                    acked[cap.metadata["capture_id"]] = r.json()["id"]
                if r.status_code in final:
                    break
                time.sleep(0.3 if r.status_code == 202 else 0.2)


def run(mode: str, n: int, clients: int, kill_every: tuple[float, float], database_url: str | None, seed: int) -> dict:
    data_dir = Path(tempfile.mkdtemp(prefix=f"foodvol-chaos-{mode}-"))
    url = database_url or f"sqlite:///{(data_dir / 'foodvol.sqlite3').resolve()}"
    engine = make_engine(url)
    migrate(engine)
    session_factory = make_session_factory(engine)
    study = f"chaos-{mode}-{seed}"  # each run its own study: a shared database holds both
    with session_factory() as s:
        token = create_token(s, "device", study_id=study, device_id=DEVICE)
    offset = {"inline": 0, "workers": 5_000}[mode]
    captures = [make_box_capture(seed * 10_000 + offset + k, device_id=DEVICE, study_id=study) for k in range(n)]
    cluster = Cluster(data_dir, database_url, mode)
    cluster.start()
    rng = random.Random(seed)
    acked: dict[str, str] = {}
    attempts: list[int] = []
    t0 = time.monotonic()
    stop_at = t0 + 30 * 60
    threads = [
        threading.Thread(target=_client, args=(cluster, token, captures[k::clients], acked, attempts, stop_at))
        for k in range(clients)
    ]
    for t in threads:
        t.start()

    def unsettled() -> int:
        with session_factory() as s:
            return s.scalar(
                select(func.count()).select_from(Capture).where(Capture.status.in_(("queued", "processing")))
            )

    # Workers measure after the answers: their kills go on until the queue is empty too.
    while any(t.is_alive() for t in threads) or (mode == "workers" and unsettled()):
        # A process takes seconds to start: kill it at a random moment after it serves again,
        # so that kills land mid-request and mid-run, not only on a process still starting.
        cluster.wait_ready()
        time.sleep(rng.uniform(*kill_every))
        if any(t.is_alive() for t in threads) or (mode == "workers" and unsettled()):
            cluster.kill_one(rng)
    stream_s = time.monotonic() - t0
    # No more kills: let reclaim, workers and the orphan sweep finish what the kills left.
    cluster.wait_ready()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and unsettled():
        time.sleep(0.5)
    time.sleep(8)  # past the orphan grace: the maintenance loop sweeps once more
    cluster.stop()

    blobs = LocalBlobStore(data_dir / "blobs")
    with session_factory() as s:
        rows = {c.capture_id: c for c in s.scalars(select(Capture).where(Capture.study_id == study))}
        versions = dict(s.execute(select(Result.capture_pk, func.count()).group_by(Result.capture_pk)).all())
        names = set(s.scalars(select(CaptureBlob.sha256).join(Capture).where(Capture.study_id == study))) | set(
            s.scalars(
                select(ResultArtefact.sha256)
                .join(Result, Result.id == ResultArtefact.result_id)
                .join(Capture, Capture.id == Result.capture_pk)
                .where(Capture.study_id == study)
            )
        )
    files = {sha for sha, _ in blobs.iter_blobs()}
    statuses = [c.status for c in rows.values()]
    counts = {
        "mode": mode,
        "captures sent": n,
        "POST attempts": len(attempts),
        "server kills": cluster.kills["server"],
        "worker kills": cluster.kills["worker"],
        "acknowledged": len(acked),
        "stored": len(rows),
        "done": statuses.count("done"),
        "failed": statuses.count("failed"),
        "stuck": sum(1 for cid in acked if cid not in rows or rows[cid].status != "done")
        + sum(1 for s in statuses if s in ("queued", "processing")),
        "processed twice": sum(1 for c in rows.values() if versions.get(c.id, 0) > 1),
        "orphan blobs": sweep_orphans(session_factory, blobs, 0.0, dry_run=True).deleted,
        "missing blobs": len(names - files),
        "stream s": round(stream_s, 1),
    }
    engine.dispose()
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.chaos", description=__doc__.split("\n\n")[0])
    parser.add_argument("--captures", type=int, default=40)
    parser.add_argument("--clients", type=int, default=3)
    parser.add_argument(
        "--kill-every", default="0.5,3", help="seconds a restarted process serves before the next kill: min,max"
    )
    parser.add_argument("--mode", choices=("inline", "workers", "both"), default="both")
    parser.add_argument("--database-url", help="default: SQLite in a fresh temporary data dir")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    lo, hi = (float(x) for x in args.kill_every.split(","))
    print(f"machine:  {describe()}")
    print(
        f"settings: {args.captures} captures, {args.clients} retrying clients, a kill {lo:g}-{hi:g} s after each restart "
        "serves, "
        f"database {'SQLite' if not args.database_url else args.database_url.split('@')[-1]}, lease 3 s, "
        "reclaim every 1 s, orphan grace 5 s, seed "
        f"{args.seed}"
    )
    ok = True
    for mode in ("inline", "workers") if args.mode == "both" else (args.mode,):
        counts = run(mode, args.captures, args.clients, (lo, hi), args.database_url, args.seed)
        print(json.dumps(counts))
        ok &= counts["acknowledged"] == counts["done"] and not (
            counts["stuck"] or counts["processed twice"] or counts["orphan blobs"] or counts["missing blobs"]
        )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
