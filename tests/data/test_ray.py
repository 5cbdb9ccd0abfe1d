"""The --ray path against a Ray head that this test starts on loopback."""

import os
import secrets
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import fingerprint
from meshgpt_data.decimate.config import DecimateConfig
from meshgpt_data.decimate.stage import decimate_tree

ray = pytest.importorskip("ray")
TESTS = Path(__file__).resolve().parents[1]  # faults.py, train_helpers.py


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ray_command(*args: str) -> list[str]:
    """The ``ray`` CLI of the Ray this interpreter imports (also one on PYTHONPATH)."""
    return [sys.executable, "-m", "ray.scripts.scripts", *args]


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory):
    """A one-node Ray cluster on loopback, with token authentication on.

    Authentication is set up the way Ray documents for clusters started by hand and does in its
    own test clusters: the mode set explicitly (``RAY_AUTH_MODE=token``, never left to the
    release's default) and a freshly generated token in a file that ``RAY_AUTH_TOKEN_PATH`` names,
    here in the test's temporary directory (nothing is written to ``~/.ray``). We keep
    authentication on rather than off so that the path every Ray >= 2.61 cluster takes, a driver
    presenting the cluster's token, is what the tests exercise. Ray before 2.52 knows no token
    authentication and ignores both variables, so the same fixture serves older Ray.
    """
    port = free_port()
    temp = tmp_path_factory.mktemp("ray")
    token = temp / "auth_token"
    token.write_text(secrets.token_hex(32))
    auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token)}
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", **auth)
    env.pop("RAY_AUTH_TOKEN", None)
    # the workers must import tests/faults.py, like the spawned local workers do
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(TESTS), env.get("PYTHONPATH")]))
    start = ray_command(
        "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
        "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
        f"--temp-dir={temp}",
    )
    done = subprocess.run(start, env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, f"ray start failed:\n{done.stdout}\n{done.stderr}"
    # this process is the driver: it needs the same mode and token as the cluster
    with pytest.MonkeyPatch.context() as mp:
        for key, value in auth.items():
            mp.setenv(key, value)
        mp.delenv("RAY_AUTH_TOKEN", raising=False)
        try:
            yield f"127.0.0.1:{port}"
        finally:
            subprocess.run(ray_command("stop", "--force"), env=env, capture_output=True, timeout=120)


@pytest.mark.slow
def test_ray_gives_the_local_dataset(ray_head, decimated, sample_tree, small_config, tmp_path):
    summary = decimate_tree(sample_tree, tmp_path / "ray", small_config, ray_address=ray_head)
    assert summary.processed == 8
    assert fingerprint(tmp_path / "ray") == fingerprint(decimated)


@pytest.mark.slow
def test_ray_crash_and_timeout(ray_head, sample_tree, tmp_path):
    import faults

    src = faults.faulty_tree(sample_tree, tmp_path)
    config = DecimateConfig(timeout=8, shard_size=2)
    summary = decimate_tree(src, tmp_path / "out", config, ray_address=ray_head, worker_fn=faults.faulty)
    reasons = {r["id"]: r["reason"] for r in summary.rejections}
    assert reasons["03001627/crash0000"] == "crashed"
    assert reasons["03001627/hang00000"] == "timeout"
    assert summary.discovered == 2 and summary.kept == 0


@pytest.mark.slow
def test_ray_without_token_is_one_line_error(ray_head, sample_tree, tmp_path):
    """A driver without the cluster's token: one line saying how to provide it, exit non-zero."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH_TOKEN")}
    env.update(HOME=str(tmp_path / "home"), RAY_USAGE_STATS_ENABLED="0")  # no ~/.ray/auth_token
    if "AuthenticationError" not in dir(ray.exceptions):
        pytest.skip(f"Ray {ray.__version__} has no token authentication")
    cli = [sys.executable, "-m", "meshgpt_data.cli", "decimate", str(sample_tree),
           "--out", str(tmp_path / "out"), "--ray", ray_head, "--no-progress"]
    done = subprocess.run(cli, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith("error: ") and "Traceback" not in done.stderr
    for hint in ("ray get-auth-token", "~/.ray/auth_token", "RAY_AUTH_TOKEN_PATH"):
        assert hint in lines[0]
    assert not (tmp_path / "out" / "index.json").exists()
