import json

from typer.testing import CliRunner

from meshgpt_model.cli import app


def test_env_reports_torch_and_devices():
    import torch

    r = CliRunner().invoke(app, ["env", "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["torch"] == torch.__version__
    assert info["cuda"] == torch.cuda.is_available()
    assert len(info["devices"]) == (torch.cuda.device_count() if info["cuda"] else 0)
