"""The ``meshgpt-model`` command line: train, sample, complete, evaluate, render, plot.

Each command parses its options, calls one library function and reports; heavy imports (torch,
bpy) happen inside the commands so that ``--help`` is instant."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(
    name="meshgpt-model",
    help="Train and use MeshGPT models on datasets written by meshgpt-data.",
    no_args_is_help=True,
    add_completion=False,
)


def environment() -> dict:
    """Versions of the model stack and the devices torch can use."""
    try:
        import torch
    except ImportError:
        return {"torch": None, "hint": "pip install 'meshgpt[model]' -c constraints/cpu.txt"}
    cuda = torch.cuda.is_available()
    return {
        "torch": torch.__version__,
        "cuda": cuda,
        "cuda_version": torch.version.cuda,
        "devices": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if cuda else [],
        "threads": torch.get_num_threads(),
    }


@app.callback()
def main() -> None:
    """Train and use MeshGPT models."""


train_app = typer.Typer(help="Train a model.", no_args_is_help=True)
evaluate_app = typer.Typer(help="Evaluate a trained model.", no_args_is_help=True)
app.add_typer(train_app, name="train")
app.add_typer(evaluate_app, name="evaluate")
from .evaluate.study.cli import study_app  # noqa: E402  (light: torch and Flask load inside the commands)

app.add_typer(study_app, name="study")

DataOpt = Annotated[Path, typer.Option("--data", exists=True, file_okay=False, help="A tokenized dataset (meshgpt-data tokenize).")]
RunArg = Annotated[Path, typer.Argument(exists=True, file_okay=False, help="A training run directory (or its checkpoint/).")]
DeviceOpt = Annotated[str, typer.Option(help="auto (CUDA when available), cpu, cuda or cuda:N.")]
PrecisionOpt = Annotated[str, typer.Option(help="bf16 (autocast; batch norms, quantizer and losses stay fp32), fp32, or auto: bf16 on CUDA, fp32 on CPU.")]
WorkersOpt = Annotated[int, typer.Option(min=0, help="DataLoader worker processes building (augmenting) batches, persistent, pinned memory on CUDA; 0: in the main process. Same batches either way; may change on --resume.")]
CompileOpt = Annotated[bool, typer.Option(help="torch.compile the model's dense parts (first steps are slow while it compiles); falls back to eager with a warning where compile is unavailable.")]


LrOpt = Annotated[Optional[float], typer.Option(help="Peak AdamW learning rate (default: the preset's; paper 1e-4).")]
WarmupOpt = Annotated[Optional[int], typer.Option(min=0, help="Linear warm-up steps (default: the preset's; paper preset 2000, the authors' code).")]
ScheduleOpt = Annotated[Optional[str], typer.Option(help="After warm-up: constant or cosine (to --min-lr at --max-steps). Default: the preset's (paper: cosine).")]
MinLrOpt = Annotated[Optional[float], typer.Option(min=0.0, help="Floor of the cosine decay (default: the preset's; paper preset 6e-5, the authors' code).")]
WeightDecayOpt = Annotated[Optional[float], typer.Option(min=0.0, help="AdamW weight decay of weight matrices; biases, norms and embeddings get none (default: the preset's; paper preset 0.1).")]
MergeOpt = Annotated[float, typer.Option(min=0.0, help="Merge decoded vertices closer than this fraction of the bounding-box diagonal (the authors' 0.01, about two bins; 0: weld equal bins only).")]


def _train_config(model: str, preset: str, **options):
    from .train.loop import train_config

    if options.get("schedule") not in (None, "constant", "cosine"):
        _fail("--schedule must be constant or cosine")
    try:
        return train_config(model, preset, **options)
    except ValueError as e:
        _fail(str(e))


def _precision(precision: str) -> str:
    if precision not in ("auto", "bf16", "fp32"):
        _fail("--precision must be auto, bf16 or fp32")
    return precision


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


MaxStepsOpt = Annotated[Optional[int], typer.Option(min=1, help="Optimizer steps (default 1000; or give --epochs).")]
EpochsOpt = Annotated[Optional[int], typer.Option(min=1, help="Train this many passes over the training meshes instead of --max-steps.")]
TimeLimitOpt = Annotated[Optional[float], typer.Option(min=0.0, help="Minutes of wall clock for this invocation: stop cleanly after the last step that fits, write a checkpoint; continue later with --resume.")]
EvalEveryOpt = Annotated[int, typer.Option(min=0, help="Steps between held-out evaluations (test split + first training meshes, un-augmented) written to metrics.csv; 0: only at the end.")]
EvaluateOpt = Annotated[bool, typer.Option(help="Evaluate on the test split (and the first training meshes) at the end and every --eval-every steps.")]
BatchSizeOpt = Annotated[Optional[int], typer.Option(min=1, help="Meshes per micro-batch per process (default: the preset's; meshgpt_model.train.loop.TRAIN_PRESETS).")]
GradAccumOpt = Annotated[Optional[int], typer.Option(min=1, help="Micro-batches per step (effective batch = batch-size x grad-accum x GPUs; paper: 64; default: the preset's).")]


def _run_length(max_steps, epochs, time_limit, eval_every) -> dict:
    """The run-length options of a train command, as TrainConfig fields."""
    if max_steps is not None and epochs is not None:
        _fail("give --max-steps or --epochs, not both")
    return {"max_steps": max_steps, "epochs": epochs, "time_limit": time_limit, "eval_every": eval_every}


def _report(trainer) -> None:
    """Final figures on stderr; exit 128 + signal number after a SIGINT / SIGTERM."""
    if not trainer.dist.main:
        return
    result = trainer.result
    typer.echo(f"trained to step {trainer.step} ({result.stopped}, {result.seconds:.0f} s); "
               f"checkpoint {trainer.checkpoint_dir}", err=True)
    if result.final:
        typer.echo("final: " + ", ".join(f"{k} {v:.4f}" for k, v in result.final.items()), err=True)
    if result.stopped != "max_steps":
        typer.echo("continue with the same command and --resume", err=True)
    if result.signal:
        raise typer.Exit(128 + result.signal)


TemperatureOpt = Annotated[float, typer.Option(min=0.0, help="Sampling temperature (0 = greedy); with --beam, the scale of the beam sampling's Gumbel noise (0 = deterministic beam search).")]
TopKOpt = Annotated[Optional[int], typer.Option(min=1, help="Sampling only (--beam 0): keep the k likeliest tokens (the authors: 200).")]
TopPOpt = Annotated[Optional[float], typer.Option(min=0.0, max=1.0, help="Sampling only (--beam 0): nucleus mass (the authors: 0.95).")]
MaxFacesOpt = Annotated[int, typer.Option(min=0, help="Stop each mesh at this many faces, prefix included (0: the model's limit, 767 for the paper preset, 800 for paper-800).")]
BeamOpt = Annotated[int, typer.Option(min=0, help="Beam width of beam sampling (default 6: the paper samples with beam search, width 6 is the authors'); 0: plain sampling.")]
LengthPenaltyOpt = Annotated[Optional[float], typer.Option(min=0.0, help="Beam search only: rank finished beams by log-probability / length^a (0: the likeliest sequence, which favours short meshes; 1: mean per token). Default: the authors' rule, a beam ends when END is the step's best candidate.")]


@train_app.command("autoencoder")
def train_autoencoder_cmd(
    data: DataOpt,
    out: Annotated[Path, typer.Option(help="Run directory: checkpoint/, metrics.csv, curves.")],
    preset: Annotated[str, typer.Option(help="'tiny' (CPU in minutes), 'micro' (the micro benchmark's) or 'paper' (the paper's sizes).")] = "tiny",
    max_steps: MaxStepsOpt = None,
    epochs: EpochsOpt = None,
    time_limit: TimeLimitOpt = None,
    batch_size: BatchSizeOpt = None,
    grad_accum: GradAccumOpt = None,
    lr: LrOpt = None,
    warmup_steps: WarmupOpt = None,
    schedule: ScheduleOpt = None,
    min_lr: MinLrOpt = None,
    weight_decay: WeightDecayOpt = None,
    face_graph: Annotated[Optional[str], typer.Option(help="Encoder graph: edge (faces sharing an edge; the paper, default) or vertex (faces sharing a vertex; the authors' code).")] = None,
    commitment_weight: Annotated[Optional[float], typer.Option(min=0.0, help="Weight of L_commit in the loss (default 1.0, the paper's).")] = None,
    commitment_reduction: Annotated[Optional[str], typer.Option(help="L_commit over the RQ levels: sum (the paper's appendix, default) or mean (the authors' code).")] = None,
    gradient_estimator: Annotated[Optional[str], typer.Option(help="Gradient through the quantizer: straight-through (the paper's) or rotation (the rotation trick). Default: the preset's.")] = None,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = "auto",
    compile: CompileOpt = False,
    workers: WorkersOpt = 0,
    seed: Annotated[int, typer.Option(help="Seed of weights, data order and augmentation.")] = 0,
    augment: Annotated[bool, typer.Option(help="Online augmentation (scale, shift, decimation variants).")] = True,
    checkpoint_every: Annotated[int, typer.Option(min=1, help="Steps between checkpoints.")] = 500,
    log_every: Annotated[int, typer.Option(min=1, help="Steps between metrics rows.")] = 10,
    eval_every: EvalEveryOpt = 0,
    evaluate: EvaluateOpt = True,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out exactly where it stopped.")] = False,
) -> None:
    """Train the graph-conv encoder, per-vertex residual VQ and ResNet decoder (paper Sec. 3.1).

    Trains on the train and pretrain splits with online augmentation; bf16 autocast on CUDA
    (--precision); run under torchrun for DDP. Checkpoints (safetensors + JSON) land in OUT/checkpoint; SIGINT /
    SIGTERM write one before exiting. Ends with the held-out figures on stderr and in metrics.csv.
    """
    from .train.autoencoder_run import train_autoencoder

    if preset not in ("tiny", "micro", "paper"):
        _fail("--preset must be tiny, micro or paper")
    if face_graph not in (None, "edge", "vertex"):
        _fail("--face-graph must be edge or vertex")
    if commitment_reduction not in (None, "sum", "mean"):
        _fail("--commitment-reduction must be sum or mean")
    if gradient_estimator not in (None, "straight-through", "rotation"):
        _fail("--gradient-estimator must be straight-through or rotation")
    config = _train_config("autoencoder", preset, **_run_length(max_steps, epochs, time_limit, eval_every),
                           batch_size=batch_size, grad_accum=grad_accum,
                           lr=lr, warmup_steps=warmup_steps, schedule=schedule, min_lr=min_lr,
                           weight_decay=weight_decay, device=device, seed=seed,
                           checkpoint_every=checkpoint_every, log_every=log_every,
                           precision=_precision(precision), compile=compile, num_workers=workers)
    model_options = {"face_graph": face_graph, "commitment_weight": commitment_weight,
                     "commitment_reduction": commitment_reduction, "gradient_estimator": gradient_estimator}
    try:
        trainer = train_autoencoder(data, out, preset, config, augment=augment, resume=resume, evaluate=evaluate,
                                    model_options={k: v for k, v in model_options.items() if v is not None})
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        _fail(str(e))
    _report(trainer)


@train_app.command("gpt")
def train_gpt_cmd(
    data: DataOpt,
    out: Annotated[Path, typer.Option(help="Run directory: checkpoint/, metrics.csv, curves.")],
    autoencoder: Annotated[Optional[Path], typer.Option(exists=True, file_okay=False, help="A trained autoencoder run (frozen; its codes are the tokens). Not needed with --tokens coordinates.")] = None,
    preset: Annotated[str, typer.Option(help="'tiny' (CPU), 'micro' (the micro benchmark's: at most 96 faces), 'paper' (24 layers, 16 heads, 768 wide, context 4608: at most 767 faces) or 'paper-800' (context 4802: the dataset's 800 faces).")] = "tiny",
    tokens: Annotated[str, typer.Option(help="'codes' (the paper) or 'coordinates' (the naive 9 tokens per face baseline).")] = "codes",
    category: Annotated[Optional[list[str]], typer.Option("--categories", help="Only these categories (fine-tuning; repeatable).")] = None,
    init_from: Annotated[Optional[Path], typer.Option(help="Start from this GPT run's weights (pretrain -> fine-tune).")] = None,
    max_steps: MaxStepsOpt = None,
    epochs: EpochsOpt = None,
    time_limit: TimeLimitOpt = None,
    batch_size: BatchSizeOpt = None,
    grad_accum: GradAccumOpt = None,
    lr: LrOpt = None,
    warmup_steps: WarmupOpt = None,
    schedule: ScheduleOpt = None,
    min_lr: MinLrOpt = None,
    weight_decay: WeightDecayOpt = None,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = "auto",
    compile: CompileOpt = False,
    workers: WorkersOpt = 0,
    seed: Annotated[int, typer.Option(help="Seed of weights, data order and augmentation.")] = 0,
    augment: Annotated[bool, typer.Option(help="Online augmentation before encoding.")] = True,
    augment_draws: Annotated[int, typer.Option(min=0, help="Cycle this many augmentations per mesh (epoch e reuses epoch e - N's) and encode each once: later epochs read cached codes and skip the frozen encoder and the augmentation. For small sets trained many epochs (the mini benchmark); memory about 30 bytes per face and draw. 0: a fresh augmentation every epoch, encoded every time.")] = 0,
    fine_layers: Annotated[Optional[int], typer.Option(min=0, help="0: the paper's flat GPT (every layer over every token). N > 0: hierarchical (not in the paper; meshgpt-pytorch's layout): the preset's layers run over one token per face, N more over each face's tokens; about D times less trunk work per token, whole sequences (no windows). Default: the preset's (flat for tiny and paper). Sampling reads it from the checkpoint.")] = None,
    checkpoint_every: Annotated[int, typer.Option(min=1, help="Steps between checkpoints.")] = 500,
    log_every: Annotated[int, typer.Option(min=1, help="Steps between metrics rows.")] = 10,
    eval_every: EvalEveryOpt = 0,
    evaluate: EvaluateOpt = True,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out exactly.")] = False,
) -> None:
    """Train the decoder-only transformer on the frozen encoder's codes (paper Sec. 3.2).

    Sequences longer than the context train as windows of the context length starting every half
    context (whole faces), one drawn per mesh and step. SIGINT / SIGTERM write a checkpoint before
    exiting; the run ends with held-out next-token loss and accuracy on stderr and in metrics.csv.
    """
    from .train.gpt_run import train_gpt

    if preset not in ("tiny", "micro", "paper", "paper-800") or tokens not in ("codes", "coordinates"):
        _fail("--preset must be tiny, micro, paper or paper-800, --tokens codes or coordinates")
    if autoencoder is None and tokens == "codes":
        _fail("--autoencoder is required with --tokens codes (the GPT learns that autoencoder's codes)")
    config = _train_config("gpt", preset, **_run_length(max_steps, epochs, time_limit, eval_every),
                           batch_size=batch_size, grad_accum=grad_accum,
                           lr=lr, warmup_steps=warmup_steps, schedule=schedule, min_lr=min_lr,
                           weight_decay=weight_decay, device=device, seed=seed,
                           checkpoint_every=checkpoint_every, log_every=log_every,
                           precision=_precision(precision), compile=compile, num_workers=workers)
    try:
        trainer = train_gpt(data, autoencoder, out, preset, config, tokens=tokens, categories=category,
                            init_from=init_from, augment=augment, resume=resume, evaluate=evaluate,
                            augment_draws=augment_draws, fine_layers=fine_layers)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        _fail(str(e))
    _report(trainer)


@app.command()
def sample(
    run: RunArg,
    out: Annotated[Path, typer.Option(help="Directory for sample-NNNN.obj and manifest.jsonl.")],
    num: Annotated[int, typer.Option(min=1, help="Meshes to generate.")] = 4,
    temperature: TemperatureOpt = 1.0,
    top_k: TopKOpt = None,
    top_p: TopPOpt = None,
    beam: BeamOpt = 6,
    seed: Annotated[int, typer.Option(help="Same seed, same meshes.")] = 0,
    batch_size: Annotated[int, typer.Option(min=1, help="Sequences generated together (sampling; beams run one mesh at a time).")] = 8,
    merge_distance: MergeOpt = 0.01,
    max_faces: MaxFacesOpt = 0,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = "auto",
    compile: CompileOpt = False,
    length_penalty: LengthPenaltyOpt = None,
    prompt_from: Annotated[Optional[Path], typer.Option(exists=True, file_okay=False, help="A tokenized dataset: prompt each mesh with the first --prompt-faces faces of one of its training shapes, drawn at random (the authors' inference; the prompt stays in the mesh).")] = None,
    prompt_faces: Annotated[int, typer.Option(min=1, help="Faces of each prompt (with --prompt-from; the authors: 4).")] = 4,
) -> None:
    """Generate meshes: beam sampling of width 6 by default (the paper samples with beam search;
    width 6 is the authors'), or --beam 0 for plain sampling (the authors' alternative: --top-k
    200 --top-p 0.95); codes with a KV cache until END (only at a face boundary) or the context
    limit, decoded by the VQ decoder, close vertices merged; writes OBJ + manifest.jsonl."""
    from .train.gpt_run import sample_meshes

    try:
        records = sample_meshes(run, out, num, temperature, top_k, top_p, beam, seed, device, batch_size,
                                merge_distance=merge_distance, max_faces=max_faces,
                                precision=_precision(precision), compile=compile, length_penalty=length_penalty,
                                prompt_from=prompt_from, prompt_faces=prompt_faces)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    typer.echo(f"wrote {len(records)} meshes to {out}", err=True)


@app.command()
def complete(
    run: RunArg,
    partial: Annotated[Path, typer.Option(exists=True, dir_okay=False, help="A partial mesh (OBJ/PLY/OFF/STL/GLB).")],
    out: Annotated[Path, typer.Option(help="Directory for completion-NNNN.obj and manifest.jsonl.")],
    num: Annotated[int, typer.Option(min=1)] = 4,
    temperature: TemperatureOpt = 1.0,
    top_k: TopKOpt = None,
    top_p: TopPOpt = None,
    beam: BeamOpt = 6,
    up_axis: Annotated[str, typer.Option(help="Vertical axis of the partial mesh's file.")] = "y",
    seed: Annotated[int, typer.Option()] = 0,
    merge_distance: MergeOpt = 0.01,
    max_faces: MaxFacesOpt = 0,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = "auto",
    length_penalty: LengthPenaltyOpt = None,
) -> None:
    """Complete a partial mesh: normalise, order and encode it, use its codes as the prefix, then
    beam-sample (default width 6) or sample (--beam 0) the rest; close vertices merged."""
    from .train.gpt_run import partial_prefix, sample_meshes

    try:
        prefix = partial_prefix(run, partial, up_axis=up_axis, device=device)
        records = sample_meshes(run, out, num, temperature, top_k, top_p, beam, seed, device, prefix=prefix,
                                stem="completion", merge_distance=merge_distance, max_faces=max_faces,
                                precision=_precision(precision), length_penalty=length_penalty)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    typer.echo(f"wrote {len(records)} completions of {partial} ({len(prefix)} prefix tokens) to {out}", err=True)


@evaluate_app.command("autoencoder")
def evaluate_autoencoder_cmd(
    run: RunArg,
    data: DataOpt,
    split: Annotated[str, typer.Option(help="train, test, pretrain or all.")] = "test",
    batch_size: Annotated[int, typer.Option(min=1)] = 16,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = "auto",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Triangle accuracy and cross-entropy over a split, un-augmented."""
    from .train.autoencoder_run import evaluate_autoencoder

    try:
        result = evaluate_autoencoder(run, data, None if split == "all" else split, batch_size, device,
                                      precision=_precision(precision)).to_dict()
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    typer.echo(json.dumps(result) if as_json else "\n".join(f"{k}: {v}" for k, v in result.items()))


SamplesOpt = Annotated[Path, typer.Option("--samples", help="Folder of generated meshes (OBJ/PLY/OFF/STL/GLB, searched recursively; a first-level subfolder names the category).")]
CategoryOpt = Annotated[Optional[list[str]], typer.Option("--category", help="Only these reference categories (names or synset ids; repeatable).")]
PointsOpt = Annotated[int, typer.Option(min=16, help="Points sampled uniformly on each surface (paper: 2048).")]
UpAxisOpt = Annotated[str, typer.Option(help="Vertical axis of the sample files: z (this project's samples, canonical frame) or y (ShapeNet-style).")]
MetricSeedOpt = Annotated[int, typer.Option(help="Seed of the surface sampling (each shape's points follow from it and the shape's content).")]
MetricDeviceOpt = Annotated[str, typer.Option(help="Where the Chamfer distances run: auto (CUDA when available), cpu, cuda or cuda:N.")]


def _split_arg(split: str) -> str | None:
    if split not in ("train", "test", "pretrain", "all"):
        _fail("--split must be train, test, pretrain or all")
    return None if split == "all" else split


@evaluate_app.command("generation")
def evaluate_generation_cmd(
    samples: SamplesOpt,
    reference: Annotated[Path, typer.Option(exists=True, file_okay=False, help="A tokenized dataset (meshgpt-data tokenize).")],
    split: Annotated[str, typer.Option(help="Reference split: train, test (the paper), pretrain or all.")] = "test",
    category: CategoryOpt = None,
    points: PointsOpt = 2048,
    normalization: Annotated[str, typer.Option(help="longest-side (bounding box centred, longest side 1: the data's frame), per-axis ([0,1]^3 per axis) or none; applied to both sets alike.")] = "longest-side",
    up_axis: UpAxisOpt = "z",
    seed: MetricSeedOpt = 0,
    device: MetricDeviceOpt = "auto",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object (overall figures at the top, per category under 'categories').")] = False,
    table: Annotated[Optional[Path], typer.Option(help="Also write the rows as a markdown table in the layout of the paper's Table 1.")] = None,
    method: Annotated[str, typer.Option(help="Method name for the table's Method column.")] = "MeshGPT",
) -> None:
    """MMD (x10^3), COV (%), 1-NNA (%) and mean |V|, |F| of generated meshes (paper Table 1).

    Chamfer distance (mean squared nearest-point distance, both directions summed) on 2048 points
    per surface; every generated x reference, generated x generated and reference x reference pair
    is computed once in torch (tiled to bound memory) and sliced per category. Meshes that cannot
    be sampled (no faces, zero area, unreadable) are listed under invalid_samples and left out.
    """
    from .evaluate.shape_metrics import NORMALIZATIONS, evaluate_generation, markdown_table

    if normalization not in NORMALIZATIONS:
        _fail(f"--normalization must be one of {', '.join(NORMALIZATIONS)}")
    split_name = _split_arg(split)
    try:
        report = evaluate_generation(samples, reference, split_name, category, points, normalization,
                                     up_axis, seed, device)
        if table is not None:
            table.parent.mkdir(parents=True, exist_ok=True)
            table.write_text(markdown_table(report, method))
    except (OSError, ValueError, RuntimeError) as e:  # RuntimeError: FormatError (not a dataset)
        _fail(str(e))
    result = report.to_dict()
    if as_json:
        typer.echo(json.dumps(result))
    else:
        typer.echo(markdown_table(report, method), nl=False)
    if report.invalid_samples:
        typer.echo(f"{len(report.invalid_samples)} generated meshes could not be sampled (see invalid_samples in --json)", err=True)


@evaluate_app.command("novelty")
def evaluate_novelty_cmd(
    samples: SamplesOpt,
    train: Annotated[Path, typer.Option(exists=True, file_okay=False, help="The tokenized dataset the model was trained on.")],
    out: Annotated[Path, typer.Option(help="Folder for novelty.json, novelty_hist.png and strips/.")],
    k: Annotated[int, typer.Option(min=1, help="Nearest training shapes per sample (paper: 3).")] = 3,
    split: Annotated[str, typer.Option(help="Training split to search: train (default), pretrain, test or all.")] = "train",
    category: CategoryOpt = None,
    points: PointsOpt = 2048,
    up_axis: UpAxisOpt = "z",
    seed: MetricSeedOpt = 0,
    device: MetricDeviceOpt = "auto",
    strips: Annotated[bool, typer.Option(help="Render a PNG strip per sample: the sample beside its neighbours (Blender).")] = True,
    strip_size: Annotated[int, typer.Option(min=32, help="Pixels per cell of a strip.")] = 256,
    as_json: Annotated[bool, typer.Option("--json", help="Print novelty.json's summary as JSON.")] = False,
    candidates: Annotated[int, typer.Option(min=0, help="0: score every sample against every training shape. N > 0: score all pairs on 256 points first, then each sample's N best at full resolution (much faster for large training sets; exact when the true neighbours are among them).")] = 0,
) -> None:
    """Shape novelty (paper Sec. 4.3): each sample's nearest training shapes by Chamfer distance.

    Both sets are normalised into [0,1]^3 per axis, as the paper does to discount the scale
    augmentation of generated shapes. Low distances mean retrieved-looking shapes, high ones novel.
    """
    from .evaluate.shape_metrics import novelty

    split_name = _split_arg(split)
    try:
        result = novelty(samples, train, out, k, split_name, category, points, up_axis, seed, device,
                         strips=strips, strip_size=strip_size, candidates=candidates)
    except (OSError, ValueError, RuntimeError) as e:
        _fail(str(e))
    summary = {"samples": len(result["samples"]), "nearest_chamfer": result["nearest_chamfer"],
               "invalid_samples": len(result["invalid_samples"]), "out": str(out)}
    if as_json:
        typer.echo(json.dumps(summary))
    else:
        s = result["nearest_chamfer"]
        typer.echo(f"{summary['samples']} samples; nearest-shape Chamfer median {s['p50']:.5f} "
                   f"(5%: {s['p5']:.5f}, 95%: {s['p95']:.5f}); wrote {out}/novelty.json, novelty_hist.png"
                   + (", strips/" if strips else ""))


@evaluate_app.command("fid")
def evaluate_fid_cmd(
    generated: Annotated[Path, typer.Option(exists=True, file_okay=False, help="Renders of the generated meshes (PNG/JPEG, searched recursively; meshgpt-model render).")],
    reference: Annotated[Path, typer.Option(exists=True, file_okay=False, help="Renders of the reference meshes, made with the same settings.")],
    features: Annotated[Path, typer.Option(help="Inception-v3 FID weights you supply (pytorch-fid's pt_inception-2015-12-05-6726825d.pth, or the same tensors as .safetensors). Nothing is downloaded.")],
    batch_size: Annotated[int, typer.Option(min=1, help="Images per forward pass.")] = 32,
    device: MetricDeviceOpt = "auto",
    kid_subsets: Annotated[int, typer.Option(min=1, help="KID: random subsets averaged.")] = 100,
    kid_subset_size: Annotated[int, typer.Option(min=2, help="KID: images per subset (capped by the smaller set).")] = 1000,
    seed: Annotated[int, typer.Option(help="KID subset draws.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """FID and KID between two folders of renders (paper Table 1), over Inception-v3 pool3 features.

    Images are resized to 299x299 (bilinear) and scaled to [-1, 1] as pytorch-fid does; RGBA
    images are composited over white (pytorch-fid drops alpha; this project's renders are RGB). FID in float64 from the features' means and covariances; KID: unbiased MMD^2
    with the cubic polynomial kernel, mean and std over subsets.
    """
    from .evaluate.fid import evaluate_fid

    try:
        result = evaluate_fid(generated, reference, features, batch_size, device, kid_subsets, kid_subset_size, seed)
    except (OSError, ValueError, RuntimeError) as e:  # RuntimeError: --device cuda without CUDA
        _fail(str(e))
    if as_json:
        typer.echo(json.dumps(result))
    else:
        typer.echo(f"FID {result['fid']:.3f}  KID {result['kid']:.5f} ± {result['kid_std']:.5f}  "
                   f"({result['generated_images']} generated vs {result['reference_images']} reference images)")


@app.command()
def reconstruct(
    run: RunArg,
    data: DataOpt,
    out: Annotated[Path, typer.Option(help="Directory for <id>.orig.obj and <id>.recon.obj.")],
    split: Annotated[str, typer.Option(help="train, test, pretrain or all.")] = "test",
    limit: Annotated[int, typer.Option(min=0, help="At most this many meshes (0: all).")] = 0,
    merge_distance: MergeOpt = 0.01,
    device: DeviceOpt = "auto",
) -> None:
    """Encode and decode meshes; write the reconstruction (close vertices merged) beside the original."""
    from .train.autoencoder_run import reconstruct as run_reconstruct

    try:
        n = run_reconstruct(run, data, out, None if split == "all" else split, limit, device=device,
                            merge_distance=merge_distance)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    typer.echo(f"wrote {n} reconstructions to {out}", err=True)


@app.command()
def encode(
    run: RunArg,
    data: DataOpt,
    out: Annotated[Path, typer.Option(help="Sharded dataset of code sequences to write.")],
    device: DeviceOpt = "auto",
    overwrite: Annotated[bool, typer.Option(help="Replace an existing codes dataset.")] = False,
) -> None:
    """Write each mesh's code sequence (faces x 6) to a sharded zarr dataset (meshgpt-codes)."""
    from meshgpt_data.formats.writer import OutputError

    from .train.autoencoder_run import encode_dataset

    try:
        totals = encode_dataset(run, data, out, device=device, overwrite=overwrite)
    except (FileNotFoundError, ValueError, OutputError) as e:
        _fail(str(e))
    typer.echo(f"encoded {totals['models']} meshes ({totals['faces']} faces) into {out}", err=True)


@app.command()
def render(
    source: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="A folder of meshes (OBJ/PLY/OFF/STL/GLB, recursive) or a tokenized dataset.")],
    out: Annotated[Path, typer.Option(help="Folder for <name>/view_0.png .. view_7.png, render_manifest.json, render_failures.jsonl.")],
    size: Annotated[int, typer.Option(min=16, help="Pixels per square view.")] = 256,
    engine: Annotated[str, typer.Option(help="cycles (metallic Principled BSDF, path traced on the CPU; the paper's look) or workbench (fast matcap approximation, needs EGL).")] = "cycles",
    samples: Annotated[int, typer.Option(min=1, help="Cycles samples per pixel (fixed seed, no denoiser).")] = 64,
    split: Annotated[str, typer.Option(help="For a dataset: train, test, pretrain or all.")] = "test",
    category: CategoryOpt = None,
    up_axis: UpAxisOpt = "z",
    overwrite: Annotated[bool, typer.Option(help="Render every mesh again (default: meshes whose 8 views exist are skipped, so a run resumes).")] = False,
) -> None:
    """Render 8 fixed views of every mesh with Blender headless and a metallic material (paper
    Sec. 4.1), for `evaluate fid`.

    Views at azimuths 0, 45, ..., 315 degrees, 30 degrees above the horizon, each mesh normalised
    (bounding box centred, longest side 1); deterministic PNGs on white. Meshes that cannot be
    rendered are listed in render_failures.jsonl and the run goes on. Render the generated and the
    reference meshes with the same settings.
    """
    import meshgpt_data.blender.fid_views as views  # bpy first in this process

    if engine not in ("cycles", "workbench"):
        _fail("--engine must be cycles or workbench")
    split_name = _split_arg(split)
    try:
        if (source / "index.json").exists():
            items = views.mesh_items_from_dataset(source, split_name, category)
        else:
            items = views.mesh_items_from_folder(source, up_axis)
    except (OSError, ValueError, RuntimeError) as e:
        _fail(str(e))
    if not items:
        _fail(f"no meshes to render in {source}")
    try:
        manifest = views.render_folder(items, out, size=size, engine=engine, samples=samples, overwrite=overwrite)
    except (OSError, ValueError, RuntimeError) as e:
        _fail(str(e))
    counts = manifest["counts"]
    typer.echo(f"rendered into {out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()), err=True)


@app.command()
def plot(
    run: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="A training run directory.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG to write (default RUN/curves.png).")] = None,
) -> None:
    """Draw the loss and triangle-accuracy curves of a run to PNG."""
    from .train.plots import plot_run

    try:
        path = plot_run(run, out)
    except FileNotFoundError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"wrote {path}", err=True)


@app.command()
def env(as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False) -> None:
    """Show the torch version and the devices training would use."""
    info = environment()
    if as_json:
        typer.echo(json.dumps(info))
    else:
        for k, v in info.items():
            typer.echo(f"{k}: {v}")


if __name__ == "__main__":  # python -m meshgpt_model.cli, and torchrun -m meshgpt_model.cli
    app()
