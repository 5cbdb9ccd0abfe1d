"""Host-device waits of a training step, counted with torch.profiler on the CPU
(meshgpt_model.train.syncs): at most 4 per optimizer step in the project's own code, for both
models and both presets, through the functions the CLI runs; the quantizer library's counted apart."""

import pytest

torch = pytest.importorskip("torch")

from meshgpt_model.train.autoencoder_run import train_autoencoder  # noqa: E402
from meshgpt_model.train.gpt_run import train_gpt  # noqa: E402
from meshgpt_model.train.config import train_config  # noqa: E402
from meshgpt_model.train.syncs import with_steps, count_syncs, syncs_per_step  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

#: The target of the project's own waits per optimizer step.
TARGET = 4
LIBRARY = ("vector_quantize_pytorch",)


def test_the_counter_sees_waits_once_and_not_host_work():
    """A deliberately bad step (a boolean mask, a scalar read, tensor repeats) is counted; a
    wrapper op counts once; host regions and torch's CPU-only checks are left out."""
    from torch.profiler import record_function

    x = torch.randn(50)
    with count_syncs() as bad:
        y = x[x > 0]  # nonzero
        float(y.sum())  # a scalar read
        torch.repeat_interleave(torch.arange(3), torch.tensor([1, 2, 3]))  # reads its repeats: once
        with record_function("meshgpt.host_batch"):
            float(x.sum())  # host work: not counted
        torch.nn.functional.one_hot(torch.tensor([0, 2]), 3)  # CPU-only range checks
    assert bad.total == 3, bad.by_op
    assert bad.by_op == {"aten::nonzero": 1, "aten::_local_scalar_dense": 1, "aten::repeat_interleave": 1}
    assert bad.cpu_only == 2
    with count_syncs() as declared:
        with record_function("meshgpt.read_metrics"):  # a copy to the host, declared: one wait
            x.tolist()
            float(x.sum())
    assert declared.total == 1
    with count_syncs() as good:
        index = torch.arange(0, 50, 2)
        x.index_select(0, index).sum() * 2
    assert good.total == 0


@pytest.fixture(scope="module")
def tiny_autoencoder(tokenized, tmp_path_factory):
    out = tmp_path_factory.mktemp("syncs") / "ae"
    config = train_config("autoencoder", "tiny", device="cpu", max_steps=2, batch_size=2, warmup_steps=0)
    train_autoencoder(tokenized, out, "tiny", config, progress=False, evaluate=False)
    return out


def _small_paper_presets(monkeypatch):
    """The paper presets with every setting but the sizes (how many waits a step makes does
    not depend on widths, depth or codebook size; a CPU step of the full paper GPT takes
    minutes): two RQ levels, Gumbel code sampling, straight-through, dead codes, k-means, the
    paper's training schedule; the GPT flat."""
    from meshgpt_model import presets

    monkeypatch.setitem(presets.AUTOENCODER, "paper", dict(
        encoder_widths=(32, 96), code_dim=32, codebook_size=256, kmeans_init_vectors=512,
        decoder_widths=(64, 64), decoder_blocks=(1, 1)))
    monkeypatch.setitem(presets.GPT, "paper", dict(n_layer=2, n_head=2, n_embd=64))


@pytest.mark.parametrize("model, preset", [("autoencoder", "tiny"), ("autoencoder", "paper"),
                                           ("gpt", "tiny"), ("gpt", "paper")])
@pytest.mark.slow
def test_training_step_waits_for_the_device_at_most_four_times(model, preset, tokenized, tiny_autoencoder, tmp_path,
                                                                monkeypatch):
    """N against 2N optimizer steps of the CLI's training functions (CLI default logging: one
    metrics read per 10 steps), the difference per step, micro-batches of 2 meshes. The paper
    presets at small sizes (:func:`_small_paper_presets`). The GPT reads the tiny
    autoencoder's codes (its vocabulary); its frozen encoder's quantizer is the library's share."""
    if preset == "paper":
        _small_paper_presets(monkeypatch)
    runs = iter(range(100))
    base = train_config(model, preset, device="cpu", batch_size=2, grad_accum=1, warmup_steps=0,
                        checkpoint_every=10_000, precision="fp32")

    def train(n: int) -> None:
        out = tmp_path / f"run{next(runs)}"
        if model == "autoencoder":
            train_autoencoder(tokenized, out, preset, with_steps(base, n), progress=False, evaluate=False)
        else:
            train_gpt(tokenized, tiny_autoencoder, out, preset, with_steps(base, n), progress=False, evaluate=False)

    steps = 10
    per_step, diff = syncs_per_step(train, steps, LIBRARY)
    library = diff.by_source.get(LIBRARY[0], 0) / steps
    own = per_step - library
    report = f"{model} {preset}: {own:g} own + {library:g} library waits per step ({dict(diff.by_op)})"
    print(report)
    assert own <= TARGET, report
