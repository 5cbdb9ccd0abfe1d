"""Load test of ``meshgpt-model study serve`` on loopback: N concurrent participants, each voting
through every pair like a browser (page, its two meshes, the vote), then a check that every vote
is stored exactly once. Bounded: every request has a timeout and the whole run a deadline; the
server is killed at the end.

    python bench/bench_study.py [--participants 20 --pairs 25 --deadline 300]

25 pairs x 2 questions = 50 votes per participant, 1,000 for 20 participants. Prints the
latencies (median, p95, max) of the pair page, the page with its two meshes, and the vote.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import requests
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshgpt_model.evaluate.study import create_study  # noqa: E402


def make_methods(root: Path, n: int) -> tuple[Path, Path]:
    a, b = root / "ours", root / "baseline"
    a.mkdir()
    b.mkdir()
    for i in range(n):
        trimesh.creation.icosphere(2, radius=0.4 + 0.01 * i).export(a / f"s{i:03d}.obj")  # 320 faces
        trimesh.creation.cylinder(0.3, 1.0, sections=40 + i).export(b / f"s{i:03d}.obj")  # ~160 faces
    return a, b


def participant(base: str, deadline: float, timings: dict, errors: list, lock: threading.Lock) -> None:
    page_s, full_s, vote_s = [], [], []
    try:
        with requests.Session() as s:
            s.get(base + "/", timeout=10)
            while time.monotonic() < deadline:
                t0 = time.perf_counter()
                r = s.get(base + "/pair", timeout=10)
                t1 = time.perf_counter()
                if r.url.endswith("/thanks"):
                    break
                for asset in re.findall(r'data-mesh="(/asset/[0-9a-f]{16}\.bin)"', r.text):
                    s.get(base + asset, timeout=10).raise_for_status()
                t2 = time.perf_counter()
                csrf = re.search(r'name="csrf" value="([^"]+)"', r.text).group(1)
                pair = re.search(r'name="pair" value="(\d+)"', r.text).group(1)
                v = s.post(base + "/vote", data={"csrf": csrf, "pair": pair, "shape": "left", "triangulation": "right"},
                           timeout=10, allow_redirects=False)
                t3 = time.perf_counter()
                if v.status_code != 303:
                    raise RuntimeError(f"vote answered {v.status_code}")
                page_s.append(t1 - t0)
                full_s.append(t2 - t0)
                vote_s.append(t3 - t2)
    except Exception as e:  # noqa: BLE001  (reported)
        with lock:
            errors.append(f"{type(e).__name__}: {e}")
    with lock:
        timings["page"] += page_s
        timings["page+meshes"] += full_s
        timings["vote"] += vote_s


def stats(values: list[float]) -> dict:
    a = np.array(values) * 1000
    return {"n": len(a), "median_ms": round(float(np.median(a)), 1), "p95_ms": round(float(np.percentile(a, 95)), 1),
            "max_ms": round(float(a.max()), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--participants", type=int, default=20)
    ap.add_argument("--pairs", type=int, default=25)
    ap.add_argument("--deadline", type=float, default=300.0, help="seconds for the whole run")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        a, b = make_methods(root, args.pairs)
        study = root / "study.sqlite"
        create_study(a, b, study, pairs=args.pairs, seed=0)
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        cli = [sys.executable, "-m", "meshgpt_model.cli", "study", "serve", str(study), "--port", "0"]
        server = subprocess.Popen(cli, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, env=env, text=True)
        try:
            line = ""
            start = time.monotonic()
            while "http://" not in line and time.monotonic() - start < 60:
                line = server.stderr.readline()
            base = re.search(r"(http://127\.0\.0\.1:\d+)", line).group(1)
            threading.Thread(target=lambda: [None for _ in server.stderr], daemon=True).start()  # drain the log
            timings = {"page": [], "page+meshes": [], "vote": []}
            errors: list[str] = []
            lock = threading.Lock()
            deadline = time.monotonic() + args.deadline
            threads = [threading.Thread(target=participant, args=(base, deadline, timings, errors, lock))
                       for _ in range(args.participants)]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join(max(1.0, deadline - time.monotonic() + 15))
            wall = time.perf_counter() - t0
        finally:
            server.send_signal(signal.SIGKILL)  # no clean shutdown: what was acknowledged must be on disk
            server.wait(10)
        con = sqlite3.connect(study)
        total, distinct = con.execute("SELECT COUNT(*), COUNT(DISTINCT participant || ':' || pair || ':' || question) FROM votes").fetchone()
        per = [n for (n,) in con.execute("SELECT COUNT(*) FROM votes GROUP BY participant")]
        con.close()
        expected = args.participants * args.pairs * 2
        report = {
            "participants": args.participants, "pairs": args.pairs, "expected_votes": expected,
            "stored_votes": total, "distinct_votes": distinct, "votes_per_participant": sorted(set(per)),
            "acknowledged_votes": 2 * len(timings["vote"]), "errors": errors, "wall_s": round(wall, 2),
            **{k: stats(v) for k, v in timings.items() if v},
        }
        print(json.dumps(report, indent=2))
        ok = total == distinct == expected == report["acknowledged_votes"] and not errors
        print("all votes stored exactly once" if ok else "MISMATCH")
        sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
