"""The ``meshgpt-model`` command line: train, sample, complete, evaluate, render, plot.

Each command parses its options, calls one library function and reports; heavy imports (torch,
bpy) happen inside the commands so that ``--help`` is instant, and every check that needs no
model (a choice, a device name, the kind of a run directory, a run about to be overwritten) is
answered before them (``bench/cli_latency.py`` times it)."""

from __future__ import annotations

import json
import re
import signal
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from meshgpt_data.console.app import App, add_version_option, counted, replaceable_output
from meshgpt_data.console.signals import sigterm_stops

from . import presets
from .nn.vertex_decoding import DEFAULT_RULE, RULES

#: The ``--preset`` choices (:mod:`meshgpt_model.presets`).
AUTOENCODER_PRESETS = presets.names("autoencoder")
GPT_PRESETS = presets.names("gpt")

app = App(name="meshgpt-model", add_completion=True)
add_version_option(app, "meshgpt-model", "Train and use MeshGPT models on datasets written by meshgpt-data.")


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


train_app = App(help="Train the autoencoder, then the GPT on its codes.")
evaluate_app = App(help="Evaluate a trained model or generated meshes.")
app.add_typer(train_app, name="train")
app.add_typer(evaluate_app, name="evaluate")
from .evaluate.study.cli import study_app  # noqa: E402  (light: torch and Flask load inside the commands)

app.add_typer(study_app, name="study")

def _device(value: str) -> str:
    """``--device``: checked here, before torch loads (a typo is answered at once)."""
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", value):
        raise typer.BadParameter(f"{value!r} is not one of auto, cpu, cuda, cuda:N (N a GPU number)")
    return value


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _require(run: Path, kind: str, command: str) -> None:
    """A one-line error (exit 2) unless ``run`` holds a checkpoint of ``kind``; reads JSON only."""
    from .train.runs import RunError, require_run

    try:
        require_run(run, kind, command)
    except RunError as e:
        _fail(str(e))


def _prepare_out(out: Path, kind: str, resume: bool, overwrite: bool) -> None:
    """``train``'s run protection, before the heavy imports (the library checks it again)."""
    from .train.runs import RunError, prepare_out

    try:
        if resume or not overwrite:  # --overwrite clears the run in the library, after every other check
            prepare_out(out, kind, resume=resume, overwrite=False)
    except RunError as e:
        _fail(str(e))


DataOpt = Annotated[Path, typer.Option("--data", exists=True, file_okay=False, help="A tokenized dataset (meshgpt-data tokenize).")]
RunArg = Annotated[Path, typer.Argument(exists=True, file_okay=False, metavar="RUN", help="A training run directory (or its checkpoint/).")]
DeviceOpt = Annotated[str, typer.Option(callback=_device, metavar="<auto|cpu|cuda|cuda:N>", help="Where to run; auto: CUDA when available.")]
PrecisionOpt = Annotated[Literal["auto", "bf16", "fp32"], typer.Option(help="auto: bf16 on CUDA, and for training on CPUs with bf16 instructions (avx512_bf16, amx_bf16); fp32 otherwise. bf16 is autocast; batch norms, quantizer and losses stay fp32.")]
WorkersOpt = Annotated[int, typer.Option(min=0, help="DataLoader worker processes that build the batches (0: in this process). The batches are the same either way.")]
CompileOpt = Annotated[bool, typer.Option("--compile/--no-compile", help="torch.compile the model's dense parts; the first steps are slow while it compiles. Falls back to eager with a warning where compile is unavailable.")]
ProgressOpt = Annotated[bool, typer.Option(help="Progress on stderr: a live line on a terminal, else a line every --progress-every seconds.")]
ProgressEveryOpt = Annotated[float, typer.Option(min=0.0, metavar="SECONDS", help="Without a terminal: seconds between progress lines (0: only the first and the last).")]

LrOpt = Annotated[Optional[float], typer.Option(help="Peak AdamW learning rate (default: the preset's; paper 1e-4).")]
WarmupOpt = Annotated[Optional[int], typer.Option(min=0, help="Linear warm-up steps (default: the preset's; paper 2000, the authors' value).")]
ScheduleOpt = Annotated[Optional[Literal["constant", "cosine"]], typer.Option(help="The rate after warm-up; cosine decays to --min-lr at the run's end. Default: the preset's (paper: cosine).")]
MinLrOpt = Annotated[Optional[float], typer.Option(min=0.0, help="Floor of the cosine decay (default: the preset's; paper 6e-5).")]
WeightDecayOpt = Annotated[Optional[float], typer.Option(min=0.0, help="AdamW weight decay of the weight matrices (default: the preset's; paper 0.1).")]
MergeOpt = Annotated[float, typer.Option(min=0.0, metavar="FRACTION", help="Merge decoded vertices closer than this fraction of the bounding-box diagonal (the authors' 0.01, about two bins; 0: equal bins only).")]


def _train_config(model: str, preset: str, **options):
    from .train.config import train_config

    try:
        return train_config(model, preset, **options)
    except ValueError as e:
        _fail(str(e))


MaxStepsOpt = Annotated[Optional[int], typer.Option(min=1, help="Optimizer steps (default 1000, or none with --time-limit alone).")]
EpochsOpt = Annotated[Optional[int], typer.Option(min=1, help="Train this many passes over the training meshes instead of --max-steps.")]
TimeLimitOpt = Annotated[Optional[float], typer.Option(min=0.0, metavar="MINUTES", help="Alone: train for this long in all (a cosine decays over it; --resume gets what is left). With --max-steps or --epochs: stop this invocation after the last step that fits.")]
EvalEveryOpt = Annotated[int, typer.Option(min=0, help="Steps between held-out evaluations written to metrics.csv (0: only at the end).")]
EvaluateOpt = Annotated[bool, typer.Option(help="Evaluate on the test split and the first training meshes, un-augmented, at the end and every --eval-every steps.")]
BatchSizeOpt = Annotated[Optional[int], typer.Option(min=1, help="Meshes per micro-batch per process (default: the preset's).")]
GradAccumOpt = Annotated[Optional[int], typer.Option(min=1, help="Micro-batches per optimizer step (default: the preset's). The effective batch is batch-size x grad-accum x GPUs; the paper's is 64.")]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Continue the run in --out where it stopped.")]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Replace the run in --out (its checkpoint, metrics and logs) with a new one.")]


def _run_length(max_steps, epochs, time_limit, eval_every) -> dict:
    """The run-length options of a train command, as TrainConfig fields: ``--time-limit``
    alone is the run's length (no step cap)."""
    if max_steps is not None and epochs is not None:
        _fail("give --max-steps or --epochs, not both")
    if time_limit and max_steps is None and epochs is None:
        max_steps = 0
    return {"max_steps": max_steps, "epochs": epochs, "time_limit": time_limit, "eval_every": eval_every}


def _report(trainer) -> None:
    """Final figures on stderr; exit 128 + signal number after a SIGINT / SIGTERM."""
    from meshgpt_data.console.progress import duration

    if not trainer.dist.main:
        return
    result, cfg = trainer.result, trainer.config
    budget = cfg.time_budget and result.stopped == "time_limit"
    why = f"its --time-limit of {cfg.time_limit:g} minutes" if budget else result.stopped.replace("_", " ")
    typer.echo(f"trained to step {trainer.step:,} ({why}; {duration(result.seconds)} in this run); "
               f"checkpoint {trainer.checkpoint_dir}", err=True)
    if result.final:
        typer.echo("final: " + ", ".join(f"{k} {v:.4f}" for k, v in result.final.items()), err=True)
    if result.stopped not in ("max_steps",) and not budget:
        typer.echo("continue it with the same command and --resume", err=True)
    if result.signal:
        raise typer.Exit(128 + result.signal)


#: The default sampler of ``sample`` and ``complete``: plain sampling at temperature 0.5, chosen from
#: measurements of validity, face counts and coverage (docs/micro_benchmark.md, "Samplers").
DEFAULT_TEMPERATURE = 0.5
DecodeOpt = Annotated[Literal[RULES], typer.Option(help="How the autoencoder's logits become coordinates: 'vertex' (default), one position per code tuple (its logits summed over every face it is in), the three corners of a face on distinct positions where the logits allow; 'corner', each face corner's most likely bins (the paper's and the authors' decoding). Coordinate tokens need no decoding.")]
DistinctFacesOpt = Annotated[bool, typer.Option("--distinct-faces/--allow-repeated-faces", help="--distinct-faces (default): a face never repeats an earlier face's vertex tokens (in any corner order; the rule removes that choice and renormalises). --allow-repeated-faces samples the model's distribution as it is.")]
NearRepeatsOpt = Annotated[Optional[int], typer.Option(min=0, help="With --distinct-faces: a face also repeats an earlier one when it differs from it only in the last N tokens of its third vertex (default: 1 for learned tokens, whose finest residual code then decodes onto the earlier vertex; 0 for coordinates).")]
TemperatureOpt = Annotated[float, typer.Option(min=0.0, help="Sampling temperature (default 0.5; 0: greedy); with --beam, the scale of the beams' Gumbel noise (0: deterministic beam search, the authors' with --prompt-from).")]
TopKOpt = Annotated[Optional[int], typer.Option(min=1, help="With --beam 0: keep the k likeliest tokens (the authors: 200).")]
TopPOpt = Annotated[Optional[float], typer.Option(min=0.0, max=1.0, help="With --beam 0: nucleus mass (the authors: 0.95).")]
MaxFacesOpt = Annotated[int, typer.Option(min=0, help="Stop each mesh at this many faces, prefix included (0: the model's limit, 256 for tiny, 767 for paper). Bounds the time a mesh can take.")]
BeamOpt = Annotated[int, typer.Option(min=0, help="0 (default): plain sampling. N: beam search of width N (the paper's beam sampling; the authors use 6 and prompt each mesh, see --prompt-from), about N times the work.")]
LengthPenaltyOpt = Annotated[Optional[float], typer.Option(min=0.0, help="Beam search: rank finished beams by log-probability / length^a (0: likeliest, favours short meshes; 1: mean per token). Default: the authors' rule (a beam ends when END is the step's best candidate).")]


#: The options both train commands share (the run's directory, seed and log), beside the
#: optimiser and run-length options above.
RunOutOpt = Annotated[Path, typer.Option(help="Run directory: checkpoint/, metrics.csv, train_config.json.")]
SeedOpt = Annotated[int, typer.Option(help="Seed of weights, data order and augmentation.")]
CheckpointEveryOpt = Annotated[int, typer.Option(min=1, help="Steps between checkpoints.")]
LogEveryOpt = Annotated[int, typer.Option(min=1, help="Steps between metrics.csv rows.")]


@train_app.command("autoencoder")
def train_autoencoder_cmd(
    data: DataOpt,
    out: RunOutOpt,
    preset: Annotated[Literal[AUTOENCODER_PRESETS], typer.Option(help="tiny: learns on a CPU in minutes; micro: the micro benchmark's (1,024 codes); paper: the paper's sizes.")] = "tiny",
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
    face_graph: Annotated[Optional[Literal["edge", "vertex"]], typer.Option(help="Encoder graph: faces sharing an edge (the paper's, default) or a vertex (the authors' code).")] = None,
    commitment_weight: Annotated[Optional[float], typer.Option(min=0.0, help="Weight of L_commit in the loss (default 1.0, the paper's).")] = None,
    commitment_reduction: Annotated[Optional[Literal["sum", "mean"]], typer.Option(help="L_commit over the RQ levels: sum (the paper's appendix, default) or mean (the authors' code).")] = None,
    gradient_estimator: Annotated[Optional[Literal["straight-through", "rotation"]], typer.Option(help="Gradient through the quantizer: straight-through (the paper's) or the rotation trick. Default: the preset's.")] = None,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = "auto",
    compile: CompileOpt = False,
    workers: WorkersOpt = 0,
    seed: SeedOpt = 0,
    augment: Annotated[bool, typer.Option(help="Online augmentation: scale, shift, decimation variants.")] = True,
    checkpoint_every: CheckpointEveryOpt = 500,
    log_every: LogEveryOpt = 10,
    eval_every: EvalEveryOpt = 0,
    evaluate: EvaluateOpt = True,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    progress: ProgressOpt = True,
    progress_every: ProgressEveryOpt = 30.0,
) -> None:
    """Train the autoencoder: mesh faces to codes and back.

    The paper's Sec. 3.1: a graph-conv encoder, a per-vertex residual vector quantizer and a ResNet decoder, trained
    on the train and pretrain splits with online augmentation. Stops at --max-steps (default
    1000), after --epochs, or at --time-limit; Ctrl-C or SIGTERM finish the current step and
    write a checkpoint first. An --out that holds a run needs --resume or --overwrite. Ends
    with the held-out figures on stderr and in metrics.csv.
    """
    _prepare_out(out, "autoencoder", resume, overwrite)
    length = _run_length(max_steps, epochs, time_limit, eval_every)
    from .train.autoencoder_run import train_autoencoder

    config = _train_config("autoencoder", preset, **length,
                           batch_size=batch_size, grad_accum=grad_accum,
                           lr=lr, warmup_steps=warmup_steps, schedule=schedule, min_lr=min_lr,
                           weight_decay=weight_decay, device=device, seed=seed,
                           checkpoint_every=checkpoint_every, log_every=log_every,
                           precision=precision, compile=compile, num_workers=workers)
    model_options = {"face_graph": face_graph, "commitment_weight": commitment_weight,
                     "commitment_reduction": commitment_reduction, "gradient_estimator": gradient_estimator}
    _quiet_library_logs()
    try:
        trainer = train_autoencoder(data, out, preset, config, augment=augment, resume=resume, evaluate=evaluate,
                                    model_options={k: v for k, v in model_options.items() if v is not None},
                                    overwrite=overwrite, progress=progress, progress_every=progress_every)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        _fail(str(e))
    _report(trainer)


@train_app.command("gpt")
def train_gpt_cmd(
    data: DataOpt,
    out: RunOutOpt,
    autoencoder: Annotated[Optional[Path], typer.Option(exists=True, file_okay=False, help="A trained autoencoder run (frozen; its codes are the tokens). Not needed with --tokens coordinates.")] = None,
    preset: Annotated[Literal[GPT_PRESETS], typer.Option(help="tiny: a CPU; micro: the micro benchmark's (at most 96 faces); paper: 24 layers, 16 heads, 768 wide, context 4608 (at most 767 faces); paper-800: context 4802 (800 faces).")] = "tiny",
    tokens: Annotated[Literal["codes", "coordinates"], typer.Option(help="codes (the paper) or coordinates (the naive baseline of 9 tokens per face).")] = "codes",
    category: Annotated[Optional[list[str]], typer.Option("--categories", metavar="NAME", help="Only these categories, for fine-tuning (repeatable).")] = None,
    init_from: Annotated[Optional[Path], typer.Option(exists=True, file_okay=False, help="Start from this GPT run's weights (pretrain, then fine-tune).")] = None,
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
    seed: SeedOpt = 0,
    augment: Annotated[bool, typer.Option(help="Online augmentation before encoding.")] = True,
    augment_draws: Annotated[int, typer.Option(min=0, help="Cycle this many augmentations per mesh and encode each once (later epochs read cached codes); 0: a fresh augmentation every epoch.")] = 0,
    fine_layers: Annotated[Optional[int], typer.Option(min=0, help="0: the paper's flat GPT. N > 0: hierarchical (not the paper's): the preset's layers run over one token per face, N more over each face's tokens. Default: the preset's (flat for every preset).")] = None,
    code_inputs: Annotated[Optional[Literal["codebook", "learned", "both"]], typer.Option(help="What the GPT reads for a code: codebook (its frozen embedding, projected: the paper's), learned (a learned row per code: the paper's w/o Encoder Features ablation) or both, summed. Default: the preset's (micro: both; the others: codebook).")] = None,
    activation_checkpointing: Annotated[bool, typer.Option(help="Recompute each transformer block's activations in the backward pass instead of keeping them: less memory for the paper-size GPT for one more forward pass of each block per step; the same updates.")] = False,
    checkpoint_every: CheckpointEveryOpt = 500,
    log_every: LogEveryOpt = 10,
    eval_every: EvalEveryOpt = 0,
    evaluate: EvaluateOpt = True,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    progress: ProgressOpt = True,
    progress_every: ProgressEveryOpt = 30.0,
) -> None:
    """Train the GPT on the frozen autoencoder's codes.

    The paper's Sec. 3.2: a decoder-only transformer over each mesh's code sequence. Sequences longer than the context
    train as windows of the context length, starting every half context (whole faces). Stops
    and resumes like train autoencoder; ends with the held-out next-token loss and accuracy on
    stderr and in metrics.csv.
    """
    if autoencoder is None and tokens == "codes":
        _fail("--autoencoder is required with --tokens codes (the GPT learns that autoencoder's codes)")
    if autoencoder is not None:
        _require(autoencoder, "autoencoder", "train gpt --autoencoder")
    if init_from is not None:
        _require(init_from, "gpt", "--init-from")
    _prepare_out(out, "gpt", resume, overwrite)
    length = _run_length(max_steps, epochs, time_limit, eval_every)
    from .train.gpt_run import train_gpt

    config = _train_config("gpt", preset, **length,
                           batch_size=batch_size, grad_accum=grad_accum,
                           lr=lr, warmup_steps=warmup_steps, schedule=schedule, min_lr=min_lr,
                           weight_decay=weight_decay, device=device, seed=seed,
                           checkpoint_every=checkpoint_every, log_every=log_every,
                           precision=precision, compile=compile, num_workers=workers)
    try:
        trainer = train_gpt(data, autoencoder, out, preset, config, tokens=tokens, categories=category,
                            init_from=init_from, augment=augment, resume=resume, evaluate=evaluate,
                            augment_draws=augment_draws, fine_layers=fine_layers, overwrite=overwrite,
                            progress=progress, progress_every=progress_every, code_inputs=code_inputs,
                            activation_checkpointing=activation_checkpointing)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        _fail(str(e))
    _report(trainer)


def _sampled(records: list[dict], out: Path, noun: str, extra: str = "") -> None:
    typer.echo(f"wrote {counted(len(records), noun)}{extra} to {out} (manifest {out / 'manifest.jsonl'})", err=True)


def _interrupted(message: str, e: KeyboardInterrupt) -> None:
    typer.echo(message, err=True)
    raise typer.Exit(128 + getattr(e, "signum", signal.SIGINT))


def _stopped_sampling(e, noun: str) -> None:
    """Ctrl-C / SIGTERM during sampling: what was kept, exit 130 / 143."""
    kept = e.records
    files = f" ({kept[0]['file']} .. {kept[-1]['file']})" if len(kept) > 1 else (f" ({kept[0]['file']})" if kept else "")
    word = "terminated (SIGTERM)" if e.signum == signal.SIGTERM else "interrupted"
    lines = "its manifest line" if len(kept) == 1 else "their manifest lines"
    typer.echo(f"{word}: kept {counted(len(kept), 'finished ' + noun)}{files} and {lines} in {e.out}; "
               "the one under way was dropped", err=True)
    raise typer.Exit(128 + e.signum)


SamplesOverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Replace the meshes an earlier run wrote in --out (a non-empty --out is refused without it).")]


def _samples_out(out: Path, overwrite: bool) -> None:
    """Refuse an --out that holds files unless --overwrite replaces an earlier run's meshes."""
    refused = replaceable_output(out, overwrite, "sampled meshes")
    if refused:
        _fail(refused)


@app.command()
def sample(
    run: RunArg,
    out: Annotated[Path, typer.Option(help="Directory for sample-NNNN.obj and manifest.jsonl.")],
    num: Annotated[int, typer.Option(min=1, help="Meshes to generate.")] = 4,
    temperature: TemperatureOpt = DEFAULT_TEMPERATURE,
    top_k: TopKOpt = None,
    top_p: TopPOpt = None,
    beam: BeamOpt = 0,
    seed: Annotated[int, typer.Option(help="Same seed, same meshes.")] = 0,
    batch_size: Annotated[int, typer.Option(min=1, help="Sequences generated together with --beam 0 (beams run one mesh at a time).")] = 8,
    merge_distance: MergeOpt = 0.01,
    max_faces: MaxFacesOpt = 0,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = "auto",
    compile: CompileOpt = False,
    length_penalty: LengthPenaltyOpt = None,
    prompt_from: Annotated[Optional[Path], typer.Option(exists=True, file_okay=False, help="A tokenized dataset: prompt each mesh with the first --prompt-faces faces of a random training shape (the authors' inference; the prompt stays in the mesh).")] = None,
    prompt_faces: Annotated[int, typer.Option(min=1, help="Faces of each prompt, with --prompt-from (the authors: 4).")] = 4,
    progress: ProgressOpt = True,
    progress_every: ProgressEveryOpt = 30.0,
    decode: DecodeOpt = DEFAULT_RULE,
    distinct_faces: DistinctFacesOpt = True,
    near_repeats: NearRepeatsOpt = None,
    overwrite: SamplesOverwriteOpt = False,
) -> None:
    """Generate meshes with a trained GPT run.

    Plain sampling at temperature 0.5 by default (measured the most valid of the unconditional
    samplers, docs/micro_benchmark.md); --top-k 200 --top-p 0.95 --temperature 1 is the authors'
    sampling; --beam 6 --temperature 0 --prompt-from DATA their prompted beam search. Each mesh
    runs until the model emits END or reaches the face limit (--max-faces); its codes are decoded by the autoencoder and close vertices merged. Each OBJ and its
    manifest.jsonl line are written as soon as the mesh is done, so Ctrl-C keeps them.
    """
    _require(run, "gpt", "sample")
    _samples_out(out, overwrite)
    from .inference.sample import SampleOptions, SamplingStopped, sample_meshes

    options = SampleOptions(num=num, temperature=temperature, top_k=top_k, top_p=top_p, beam=beam, seed=seed,
                            device=device, batch_size=batch_size, merge_distance=merge_distance, max_faces=max_faces,
                            precision=precision, compile=compile, length_penalty=length_penalty,
                            prompt_from=prompt_from, prompt_faces=prompt_faces, progress=progress,
                            progress_every=progress_every, decode=decode, distinct_faces=distinct_faces,
                            near_repeats=near_repeats)
    try:
        with sigterm_stops():
            records = sample_meshes(run, out, options)
    except SamplingStopped as e:
        _stopped_sampling(e, "mesh")
    except KeyboardInterrupt as e:  # before the first mesh started (loading the model)
        _interrupted("interrupted before the first mesh: nothing was written", e)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    _sampled(records, out, "mesh")


@app.command()
def complete(
    run: RunArg,
    partial: Annotated[Path, typer.Option(exists=True, dir_okay=False, help="A partial mesh (OBJ/PLY/OFF/STL/GLB).")],
    out: Annotated[Path, typer.Option(help="Directory for completion-NNNN.obj and manifest.jsonl.")],
    num: Annotated[int, typer.Option(min=1, help="Completions to generate.")] = 4,
    temperature: TemperatureOpt = DEFAULT_TEMPERATURE,
    top_k: TopKOpt = None,
    top_p: TopPOpt = None,
    beam: BeamOpt = 0,
    up_axis: Annotated[Literal["x", "y", "z"], typer.Option(help="Vertical axis of the partial mesh's file (ShapeNet: y).")] = "y",
    seed: Annotated[int, typer.Option(help="Same seed, same completions.")] = 0,
    merge_distance: MergeOpt = 0.01,
    max_faces: MaxFacesOpt = 0,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = "auto",
    length_penalty: LengthPenaltyOpt = None,
    progress: ProgressOpt = True,
    progress_every: ProgressEveryOpt = 30.0,
    decode: DecodeOpt = DEFAULT_RULE,
    distinct_faces: DistinctFacesOpt = True,
    near_repeats: NearRepeatsOpt = None,
    overwrite: SamplesOverwriteOpt = False,
) -> None:
    """Complete a partial mesh with a trained GPT run.

    The partial mesh is normalised, ordered and encoded; its codes are the prefix, and the rest
    is sampled (default) or beam-searched (--beam N) as in sample, close vertices
    merged. Each completion is written as soon as it is done.
    """
    _require(run, "gpt", "complete")
    _samples_out(out, overwrite)
    from .inference.prompts import partial_prefix
    from .inference.sample import SampleOptions, SamplingStopped, sample_meshes

    options = SampleOptions(num=num, temperature=temperature, top_k=top_k, top_p=top_p, beam=beam, seed=seed,
                            device=device, stem="completion", merge_distance=merge_distance, max_faces=max_faces,
                            precision=precision, length_penalty=length_penalty, progress=progress,
                            progress_every=progress_every, decode=decode, distinct_faces=distinct_faces,
                            near_repeats=near_repeats)
    try:
        with sigterm_stops():
            prefix = partial_prefix(run, partial, up_axis=up_axis, device=device)
            records = sample_meshes(run, out, options, prefix=prefix)
    except SamplingStopped as e:
        _stopped_sampling(e, "completion")
    except KeyboardInterrupt as e:  # before the first completion started
        _interrupted("interrupted before the first completion: nothing was written", e)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    _sampled(records, out, "completion", f" of {partial} ({len(prefix):,} prefix tokens)")


SplitChoice = Literal["train", "test", "pretrain", "all"]


@evaluate_app.command("autoencoder")
def evaluate_autoencoder_cmd(
    run: RunArg,
    data: DataOpt,
    split: Annotated[SplitChoice, typer.Option(help="The split to score.")] = "test",
    batch_size: Annotated[int, typer.Option(min=1, help="Meshes per forward pass.")] = 16,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = "auto",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Score an autoencoder run on a split, un-augmented.

    Triangle accuracy (all 9 coordinates of a face right), coordinate accuracy and cross-entropy.
    """
    _require(run, "autoencoder", "evaluate autoencoder")
    from .train.autoencoder_run import evaluate_autoencoder

    try:
        result = evaluate_autoencoder(run, data, None if split == "all" else split, batch_size, device,
                                      precision=precision).to_dict()
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    typer.echo(json.dumps(result) if as_json else "\n".join(f"{k}: {v}" for k, v in result.items()))


SamplesOpt = Annotated[Path, typer.Option("--samples", exists=True, file_okay=False, help="Folder of generated meshes (OBJ/PLY/OFF/STL/GLB, searched recursively; a first-level subfolder names the category).")]
CategoryOpt = Annotated[Optional[list[str]], typer.Option("--category", metavar="NAME", help="Only these reference categories (names or synset ids; repeatable).")]
PointsOpt = Annotated[int, typer.Option(min=16, help="Points sampled uniformly on each surface (paper: 2048).")]
UpAxisOpt = Annotated[Literal["x", "y", "z"], typer.Option(help="Vertical axis of the sample files: z for this project's samples, y for ShapeNet-style files.")]
MetricSeedOpt = Annotated[int, typer.Option(help="Seed of the surface sampling (each shape's points follow from it and the shape's content).")]
MetricDeviceOpt = Annotated[str, typer.Option(callback=_device, metavar="<auto|cpu|cuda|cuda:N>", help="Where the Chamfer distances run; auto: CUDA when available.")]


def _split_arg(split: str) -> str | None:
    return None if split == "all" else split


def _warn(warnings: list[str]) -> None:
    for w in warnings:
        typer.echo(f"warning: {w}", err=True)


@evaluate_app.command("generation")
def evaluate_generation_cmd(
    samples: SamplesOpt,
    reference: Annotated[Path, typer.Option(exists=True, file_okay=False, help="A tokenized dataset (meshgpt-data tokenize).")],
    split: Annotated[SplitChoice, typer.Option(help="Reference split (the paper: test).")] = "test",
    category: CategoryOpt = None,
    points: PointsOpt = 2048,
    normalization: Annotated[Literal["longest-side", "per-axis", "none"], typer.Option(help="Applied to both sets alike. longest-side: bounding box centred, longest side 1 (the data's frame); per-axis: [0,1]^3 per axis.")] = "longest-side",
    up_axis: UpAxisOpt = "z",
    seed: MetricSeedOpt = 0,
    device: MetricDeviceOpt = "auto",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object (overall figures at the top, per category under 'categories').")] = False,
    table: Annotated[Optional[Path], typer.Option(help="Also write the rows as a markdown table in the layout of the paper's Table 1.")] = None,
    method: Annotated[str, typer.Option(help="Method name for the table's Method column.")] = "MeshGPT",
) -> None:
    """Score generated meshes against a reference split.

    The paper's Table 1: MMD (x10^3), COV (%), 1-NNA (%) and mean |V|, |F|, from the Chamfer distance (mean squared
    nearest-point distance, both directions summed) on 2048 points per surface. Meshes that
    cannot be sampled (no faces, zero area, unreadable) are listed under invalid_samples and left
    out. Warns when either set is too small for the figures to mean much.
    """
    from .evaluate.sample_size import generation_warnings
    from .evaluate.shape_metrics import evaluate_generation, markdown_table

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
    warnings = generation_warnings(report)
    result["warnings"] = warnings
    if as_json:
        typer.echo(json.dumps(result))
    else:
        typer.echo(markdown_table(report, method), nl=False)
    _warn(warnings)
    if report.invalid_samples:
        typer.echo(f"{len(report.invalid_samples)} generated meshes could not be sampled (see invalid_samples in --json)", err=True)


@evaluate_app.command("novelty")
def evaluate_novelty_cmd(
    samples: SamplesOpt,
    train: Annotated[Path, typer.Option(exists=True, file_okay=False, help="The tokenized dataset the model was trained on.")],
    out: Annotated[Path, typer.Option(help="Folder for novelty.json, novelty_hist.png and strips/.")],
    k: Annotated[int, typer.Option(min=1, help="Nearest training shapes per sample (paper: 3).")] = 3,
    split: Annotated[SplitChoice, typer.Option(help="The training split to search.")] = "train",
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
    """Find each sample's nearest training shapes.

    Shape novelty (paper Sec. 4.3): nearest by Chamfer distance, both sets normalised into [0,1]^3 per axis, as the paper does to
    discount the scale augmentation of generated shapes. Low distances mean retrieved-looking
    shapes, high ones novel. Warns when either set is too small for the figures to mean much.
    """
    from .evaluate.sample_size import novelty_warnings
    from .evaluate.shape_metrics import novelty

    split_name = _split_arg(split)
    try:
        result = novelty(samples, train, out, k, split_name, category, points, up_axis, seed, device,
                         strips=strips, strip_size=strip_size, candidates=candidates)
    except (OSError, ValueError, RuntimeError) as e:
        _fail(str(e))
    warnings = novelty_warnings(len(result["samples"]), result.get("train_shapes"), k)
    summary = {"samples": len(result["samples"]), "nearest_chamfer": result["nearest_chamfer"],
               "invalid_samples": len(result["invalid_samples"]), "out": str(out), "warnings": warnings}
    if as_json:
        typer.echo(json.dumps(summary))
    else:
        s = result["nearest_chamfer"]
        typer.echo(f"{counted(summary['samples'], 'sample')}; nearest-shape Chamfer median {s['p50']:.5f} "
                   f"(5%: {s['p5']:.5f}, 95%: {s['p95']:.5f}); wrote {out}/novelty.json, novelty_hist.png"
                   + (", strips/" if strips else ""))
    _warn(warnings)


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
    """FID and KID between two folders of renders.

    As in the paper's Table 1, over Inception-v3 pool3 features. Images are resized to 299x299 (bilinear) and scaled to [-1, 1] as pytorch-fid does; RGBA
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
    split: Annotated[SplitChoice, typer.Option(help="The split to reconstruct.")] = "test",
    limit: Annotated[int, typer.Option(min=0, help="At most this many meshes (0: all).")] = 0,
    merge_distance: MergeOpt = 0.01,
    device: DeviceOpt = "auto",
) -> None:
    """Encode and decode meshes with an autoencoder run.

    Writes each reconstruction (close vertices merged) beside the stored original, as
    <id>.recon.obj and <id>.orig.obj.
    """
    _require(run, "autoencoder", "reconstruct")
    from .train.autoencoder_run import reconstruct as run_reconstruct

    try:
        n = run_reconstruct(run, data, out, None if split == "all" else split, limit, device=device,
                            merge_distance=merge_distance)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    typer.echo(f"wrote {counted(n, 'reconstruction')} to {out}", err=True)


@app.command()
def encode(
    run: RunArg,
    data: DataOpt,
    out: Annotated[Path, typer.Option(help="Sharded dataset of code sequences to write.")],
    device: DeviceOpt = "auto",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing codes dataset.")] = False,
) -> None:
    """Write each mesh's code sequence to a sharded zarr dataset.

    Faces x D codes per mesh (D = 9 for the tiny preset, 6 for paper), in the meshgpt-codes format.
    """
    _require(run, "autoencoder", "encode")
    from meshgpt_data.formats.writer import OutputError

    from .train.autoencoder_run import encode_dataset

    try:
        totals = encode_dataset(run, data, out, device=device, overwrite=overwrite)
    except (FileNotFoundError, ValueError, OutputError) as e:
        _fail(str(e))
    typer.echo(f"encoded {counted(totals['models'], 'mesh')} ({counted(totals['faces'], 'face')}) into {out}", err=True)


@app.command()
def render(
    source: Annotated[Path, typer.Argument(exists=True, file_okay=False, metavar="SOURCE", help="A folder of meshes (OBJ/PLY/OFF/STL/GLB, recursive) or a tokenized dataset.")],
    out: Annotated[Path, typer.Option(help="Folder for <name>/view_0.png .. view_7.png, render_manifest.json, render_failures.jsonl.")],
    size: Annotated[int, typer.Option(min=16, help="Pixels per square view.")] = 256,
    engine: Annotated[Literal["cycles", "workbench"], typer.Option(help="cycles: metallic, path traced on the CPU (the paper's look); workbench: a fast matcap approximation (needs EGL).")] = "cycles",
    samples: Annotated[int, typer.Option(min=1, help="Cycles samples per pixel (fixed seed, no denoiser).")] = 64,
    split: Annotated[SplitChoice, typer.Option(help="For a dataset: the split to render.")] = "test",
    category: CategoryOpt = None,
    up_axis: UpAxisOpt = "z",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Render every mesh again (default: meshes whose 8 views exist are skipped, so a run resumes).")] = False,
) -> None:
    """Render 8 fixed views of every mesh, for evaluate fid.

    Blender headless with a metallic material (paper Sec. 4.1).

    Views at azimuths 0, 45, ..., 315 degrees, 30 degrees above the horizon, each mesh normalised
    (bounding box centred, longest side 1); deterministic PNGs on white. Meshes that cannot be
    rendered are listed in render_failures.jsonl and the run goes on. Render the generated and the
    reference meshes with the same settings.
    """
    import meshgpt_data.blender.fid_views as views  # bpy first in this process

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
    run: Annotated[Path, typer.Argument(exists=True, file_okay=False, metavar="RUN", help="A training run directory.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG to write (default RUN/curves.png).")] = None,
) -> None:
    """Draw the loss and accuracy curves of a run to PNG."""
    from .train.plots import plot_run

    try:
        path = plot_run(run, out)
    except FileNotFoundError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"wrote {path}", err=True)


def _quiet_library_logs() -> None:
    """vector-quantize-pytorch logs (loguru) a warning at every autoencoder run whose k-means
    initialisation gets fewer vertex vectors than codes (a small training set; "k-means init received 630 vectors for a codebook
    of 4096 - duplicates will be sampled"). It is expected at this scale and says nothing a user
    can act on, so it becomes one line of ours, once; other messages of the library pass
    unchanged. The one place that filters the library's log."""
    import sys

    try:
        from loguru import logger
    except ImportError:  # pragma: no cover - the model extra installs it
        return
    said = []

    def sink(message) -> None:
        record = message.record
        text = record["message"]
        if record["name"].startswith("vector_quantize_pytorch") and text.startswith("k-means init received"):
            if not said:
                said.append(True)
                found = re.search(r"received (\d+) vectors for a codebook of (\d+)", text)
                counts = f" ({int(found[1]):,} vertex vectors for {int(found[2]):,} codes)" if found else ""
                sys.stderr.write(f"note: the codebook starts from k-means on fewer vertex vectors than codes{counts}: "
                                 "the training set holds no more; codes beyond them start as copies and are "
                                 "re-seeded from the data as training goes on\n")
            return
        sys.stderr.write(f"{record['level'].name.lower()}: {text}\n")

    logger.remove()
    logger.add(sink, level="WARNING", format="{message}")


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
