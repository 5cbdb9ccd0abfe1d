"""--compile on CPU (torch.compile with the inductor C++ backend; gcc is on the machine): a
compiled GPT training run and compiled sampling give the eager results, and compile falls back
with a clear message where it is unavailable. Few and tiny: compiling is slow on 2 cores."""

import csv
import json

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torch_geometric")

from typer.testing import CliRunner  # noqa: E402

from meshgpt_model.cli import app  # noqa: E402
from meshgpt_model.train.device import compile_model, compile_unavailable  # noqa: E402

runner = CliRunner()
COMMON = ["--preset", "tiny", "--batch-size", "2", "--grad-accum", "1", "--lr", "1e-3", "--device", "cpu",
          "--log-every", "1", "--no-evaluate"]


def test_compile_fallback_message(monkeypatch, capsys):
    import shutil

    monkeypatch.setattr(shutil, "which", lambda name: None)
    reason = compile_unavailable(torch.device("cpu"))
    assert reason is not None and "C++ compiler" in reason
    model = torch.nn.Linear(2, 2)
    assert compile_model(model, torch.device("cpu")) is False
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--compile ignored" in err and "C++ compiler" in err
    assert getattr(model, "_compiled_call_impl", None) is None  # left eager (nn.Module.compile sets it)


@pytest.mark.slow
@pytest.mark.skipif(compile_unavailable(torch.device("cpu")) is not None, reason="torch.compile unavailable here")
def test_compiled_gpt_training_and_sampling_match_eager(tokenized, tmp_path):
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ae = tmp_path / "ae"
        r = runner.invoke(app, ["train", "autoencoder", "--data", str(tokenized), "--out", str(ae), "--max-steps", "1", *COMMON])
        assert r.exit_code == 0, r.output
        losses = {}
        for flag in ("--no-compile", "--compile"):
            out = tmp_path / f"gpt{flag}"
            r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(ae), "--out", str(out),
                                    "--max-steps", "2", flag, *COMMON])
            assert r.exit_code == 0, r.output
            losses[flag] = [float(row["loss"]) for row in csv.DictReader(open(out / "metrics.csv"))]
        assert len(losses["--compile"]) == 2
        assert losses["--compile"] == pytest.approx(losses["--no-compile"], rel=1e-4)  # same math, fused kernels
        manifests = {}
        for flag in ("--no-compile", "--compile"):
            out = tmp_path / f"samples{flag}"
            r = runner.invoke(app, ["sample", str(tmp_path / "gpt--no-compile"), "--out", str(out), "--num", "2", "--beam", "0",
                                    "--temperature", "0", "--max-faces", "3", "--device", "cpu", flag])
            assert r.exit_code == 0, r.output
            manifests[flag] = [{k: v for k, v in json.loads(line).items() if k != "seconds"}
                               for line in (out / "manifest.jsonl").read_text().splitlines()]
        assert manifests["--compile"] == manifests["--no-compile"]  # greedy: same tokens
    finally:
        torch.set_num_threads(before)
