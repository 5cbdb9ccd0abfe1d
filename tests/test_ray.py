"""The --ray path against a Ray head that this test starts on loopback."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import fingerprint
from meshgpt_data.config import DecimateConfig
from meshgpt_data.decimate import decimate_tree

ray = pytest.importorskip("ray")
TESTS = Path(__file__).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory):
    ray_bin = Path(sys.executable).parent / "ray"
    port = free_port()
    temp = tmp_path_factory.mktemp("ray")
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    # the workers must import tests/faults.py, like the spawned local workers do
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(TESTS), env.get("PYTHONPATH")]))
    start = [
        str(ray_bin), "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
        "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
        f"--temp-dir={temp}",
    ]
    subprocess.run(start, check=True, env=env, capture_output=True, timeout=180)
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([str(ray_bin), "stop", "--force"], env=env, capture_output=True, timeout=120)


def test_ray_gives_the_local_dataset(ray_head, decimated, sample_tree, small_config, tmp_path):
    summary = decimate_tree(sample_tree, tmp_path / "ray", small_config, ray_address=ray_head)
    assert summary.processed == 8
    assert fingerprint(tmp_path / "ray") == fingerprint(decimated)


def test_ray_crash_and_timeout(ray_head, sample_tree, tmp_path):
    import faults

    src = faults.faulty_tree(sample_tree, tmp_path)
    config = DecimateConfig(timeout=8, shard_size=2)
    summary = decimate_tree(src, tmp_path / "out", config, ray_address=ray_head, worker_fn=faults.faulty)
    reasons = {r["id"]: r["reason"] for r in summary.rejections}
    assert reasons["03001627/crash0000"] == "crashed"
    assert reasons["03001627/hang00000"] == "timeout"
    assert summary.discovered == 2 and summary.kept == 0
