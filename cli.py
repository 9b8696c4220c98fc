"""The ``cpn`` command line: parse options, load the config, call one function.

Each command's logic lives in a library function that takes the config, so
tests can call it without the CLI.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from cpn_data.config import Config, load_config, override
from cpn_data.errors import CpnError, InputError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Contact-Point Network: grasp labels, scenes, training, detection, evaluation.")

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", help="TOML profile (default configs/default.toml).")]
WorkersOpt = Annotated[int, typer.Option("--workers", min=1, help="Local worker processes.")]
ShardOpt = Annotated[Optional[str], typer.Option("--shard", help="Run only shard I of N ('I/N').")]
SeedOpt = Annotated[int, typer.Option("--seed", min=0, help="Random seed; item k uses default_rng([seed, k]).")]
ObjectsOpt = Annotated[str, typer.Option("--objects", help="Built-in set (primitives, procedural, "
                                          "procedural-train, procedural-test) or a folder of meshes/URDFs.")]


def _fail(exc: Exception) -> None:
    """One line on stderr and exit 2: a user's mistake (CpnError) or a file-system one (OSError)."""
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(2)


def _folder(path: Path, option: str) -> Path:
    """An output folder option: InputError if it names an existing file."""
    if path.exists() and not path.is_dir():
        raise InputError(f"{option} {path}: is a file; give a folder to write into")
    return path


def _config(path: Optional[Path], **settings) -> Config:
    return override(load_config(path), **settings)


def _unused_checkpoint(scorer: str, checkpoint: Optional[Path]) -> None:
    """Say so on stderr when --checkpoint is given to a scorer that does not read it."""
    if checkpoint is not None and scorer != "cpn":
        typer.echo(f"warning: --checkpoint {checkpoint} is not used: only --scorer cpn reads it", err=True)


def _all_failed(count: int, where: str) -> None:
    """Exit 1: a batch made nothing because every one of its ``count`` items failed (reasons in ``where``)."""
    typer.echo(f"error: all {count} item(s) failed, nothing was made ({where})", err=True)
    raise typer.Exit(1)


def _print_summary(summary: dict, made: Optional[str] = None) -> None:
    """The summary JSON on stdout; exit 1 when a batch made nothing because every item failed."""
    typer.echo(json.dumps(summary, indent=1))
    if made is not None and summary["failed"] and not summary[made] and not summary["skipped"]:
        _all_failed(len(summary["failed"]), f"the reasons are in the summary above and in {summary['out']}/summary.json")


@app.command("objects")
def objects_cmd(
    objects: Annotated[str, typer.Argument(help="Object set name or folder.")],
    config: ConfigOpt = None,
    scale: Annotated[Optional[float], typer.Option(help="Extra scale for meshes from a folder.")] = None,
):
    """List the objects of a set with their sizes."""
    from cpn_data.objects import list_objects

    try:
        cfg = _config(config, **{"objects.scale": scale})
        for line in list_objects(cfg, objects):
            typer.echo(line)
    except (CpnError, OSError) as exc:
        _fail(exc)


@app.command("label-meshes")
def label_meshes_cmd(
    objects: ObjectsOpt,
    out: Annotated[Path, typer.Option("--out", help="Output folder; labels go to OUT/labels/.")],
    config: ConfigOpt = None,
    workers: WorkersOpt = 1,
    shard: ShardOpt = None,
    seed: SeedOpt = 0,
    limit: Annotated[Optional[int], typer.Option("--limit", min=1, help="Only the first K objects.")] = None,
    scale: Annotated[Optional[float], typer.Option(help="Extra scale for meshes from a folder.")] = None,
    max_pairs: Annotated[Optional[int], typer.Option(help="Pairs sampled per object.")] = None,
    png: Annotated[Optional[bool], typer.Option("--png/--no-png", help="Write a PNG per object.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo finished items made with other settings "
                                            "(without it they are an error naming the settings).")] = False,
):
    """Repair, subdivide and label object meshes with antipodal contact pairs."""
    from cpn_data.batch import parse_shard
    from cpn_data.labels import label_meshes

    try:
        cfg = _config(config, **{"objects.scale": scale, "labels.max_pairs": max_pairs, "labels.png": png})
        summary = label_meshes(cfg, objects, _folder(out, "--out"), workers=workers, shard=parse_shard(shard), seed=seed,
                               limit=limit, overwrite=overwrite)
    except (CpnError, OSError) as exc:
        _fail(exc)
    _print_summary(summary, made="labelled")


@app.command("train")
def train_cmd(
    data: Annotated[list[Path], typer.Option("--data", help="Folder with scenes/*.h5 (make-scenes' OUT, or "
                                                     "OUT/scenes); repeat to join several.")],
    run: Annotated[Path, typer.Option("--run", help="Run folder: checkpoints/{last,best}.pt, metrics.jsonl, "
                                                   "curves.png.")],
    epochs: Annotated[Optional[int], typer.Option("--epochs", min=1, help="Epochs (total, also when resuming).")] = None,
    config: ConfigOpt = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from RUN/checkpoints/last.pt.")] = False,
    init: Annotated[Optional[Path], typer.Option("--init", help="Start a new run from this model checkpoint "
                                                 "(fine-tuning; its network settings and weights).")] = None,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu or cuda (default: cuda if present).")] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Seed of init, shuffling, pairs, augmentation.")] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", min=1, help="Volumes per step.")] = None,
    workers: Annotated[Optional[int], typer.Option("--workers", min=0, help="DataLoader workers.")] = None,
):
    """Train the Contact-Point Network on scene files (also under torchrun, one process per GPU)."""
    from cpn_train.train import train

    try:
        cfg = _config(config, **{"train.epochs": epochs, "train.seed": seed, "train.batch_size": batch_size,
                                 "train.num_workers": workers})
        summary = train(cfg, data, _folder(run, "--run"), resume=resume, device=device, init=init)
    except (CpnError, OSError) as exc:
        _fail(exc)
    if summary["rank"] == 0:
        _print_summary(summary)


@app.command("detect")
def detect_cmd(
    scene: Annotated[Path, typer.Argument(help="Scene file (scenes/<scene>.h5).")],
    out: Annotated[Path, typer.Option("--out", help="Grasps JSON to write.")],
    volume: Annotated[Optional[str], typer.Option("--volume", help="tsdf/N or tsdf_clean (default: most views).")] = None,
    scorer: Annotated[str, typer.Option("--scorer", help="cpn | antipodal | random.")] = "cpn",
    checkpoint: Annotated[Optional[Path], typer.Option("--checkpoint", help="CPN checkpoint (scorer cpn).")] = None,
    png: Annotated[Optional[Path], typer.Option("--png", help="Also draw the best grasps to this PNG.")] = None,
    config: ConfigOpt = None,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu | cuda (default: cuda if present).")] = None,
    seed: SeedOpt = 0,
    tray: Annotated[bool, typer.Option("--tray/--no-tray", help="Keep the hand out of the scene's tray walls.")] = True,
):
    """Detect grasps on one TSDF of a scene file and write them as grasps JSON."""
    from cpn_eval.detect import detect_file

    _unused_checkpoint(scorer, checkpoint)
    try:
        summary = detect_file(_config(config), scene, out, volume=volume, scorer=scorer, checkpoint=checkpoint,
                              png=png, device=device, seed=seed, tray=tray)
    except (CpnError, OSError) as exc:
        _fail(exc)
    _print_summary(summary)


def _counts(text: Optional[str]) -> Optional[list[int]]:
    """'5,10,15,20' -> [5, 10, 15, 20]; None stays None."""
    if text is None:
        return None
    try:
        counts = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        raise CpnError(f"--num-objects must be positive integers separated by commas (e.g. 5,10,15,20), got '{text}'")
    return counts


@app.command("make-scenes")
def make_scenes_cmd(
    objects: ObjectsOpt,
    labels: Annotated[Path, typer.Option("--labels", help="Folder of <object>.h5 labels (label-meshes' OUT/labels).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder; scenes go to OUT/scenes/.")],
    num_scenes: Annotated[int, typer.Option("--num-scenes", min=1, help="Scenes to make (0 .. M-1).")],
    num_objects: Annotated[Optional[str], typer.Option("--num-objects", help="Object counts (1-100) cycled "
                                                       "over the scenes, e.g. 5,10,15,20.")] = None,
    mode: Annotated[Optional[str], typer.Option("--mode", help="pile | packed | stacked.")] = None,
    views: Annotated[Optional[int], typer.Option("--views", min=1, help="Camera views per scene.")] = None,
    config: ConfigOpt = None,
    workers: WorkersOpt = 1,
    shard: ShardOpt = None,
    seed: SeedOpt = 0,
    save_depth: Annotated[Optional[bool], typer.Option("--save-depth/--no-save-depth",
                                                       help="Store the clean and noisy depth images.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo finished items made with other settings "
                                            "(without it they are an error naming the settings).")] = False,
):
    """Simulate clutter scenes, fuse noisy TSDF volumes and label contact pairs in them."""
    from cpn_data.batch import parse_shard
    from cpn_data.scenes import make_scenes

    try:
        cfg = _config(config, **{"scene.num_objects": _counts(num_objects), "scene.mode": mode,
                                 "scene.views": views, "scene.save_depth": save_depth})
        summary = make_scenes(cfg, objects, labels, _folder(out, "--out"), num_scenes, workers=workers, shard=parse_shard(shard),
                              seed=seed, overwrite=overwrite)
    except (CpnError, OSError) as exc:
        _fail(exc)
    _print_summary(summary, made="made")


@app.command("show-scene")
def show_scene_cmd(
    file: Annotated[Path, typer.Argument(help="A scenes/<scene>.h5 file.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for the PNGs.")],
    labels: Annotated[Optional[Path], typer.Option("--labels", help="Labels folder for colour images "
                                                   "(default: the one recorded in the scene).")] = None,
):
    """Write PNGs of a scene: views (colour, clean and noisy depth), TSDF slices, surface with pairs."""
    from cpn_data.show import show_scene

    try:
        for path in show_scene(file, _folder(out, "--out"), labels):
            typer.echo(str(path))
    except (CpnError, OSError) as exc:
        _fail(exc)


@app.command("eval-clutter")
def eval_clutter_cmd(
    objects: ObjectsOpt,
    out: Annotated[Path, typer.Option("--out", help="Output folder: results.json, rounds/, png/.")],
    scorer: Annotated[str, typer.Option("--scorer", help="cpn | antipodal | random.")] = "cpn",
    checkpoint: Annotated[Optional[Path], typer.Option("--checkpoint", help="CPN checkpoint (default: the "
                                                       "shipped assets/cpn.pt).")] = None,
    robot: Annotated[Optional[str], typer.Option("--robot", help="arm (closed loop, Panda arm) | hand (VGN "
                                                 "protocol, floating hand).")] = None,
    mode: Annotated[Optional[str], typer.Option("--mode", help="pile | packed | stacked.")] = None,
    num_objects: Annotated[Optional[str], typer.Option("--num-objects", help="Objects per round, 1-100 (a "
                                                       "comma list is cycled over the rounds).")] = None,
    rounds: Annotated[Optional[int], typer.Option("--rounds", min=1, help="Rounds (or, with --single, "
                                                  "trials per object).")] = None,
    noise: Annotated[Optional[bool], typer.Option("--noise/--no-noise", help="Kinect noise (default: on with "
                                                  "the arm, off with the hand).")] = None,
    single: Annotated[bool, typer.Option("--single", help="Each object alone, several trials each.")] = False,
    open_loop: Annotated[bool, typer.Option("--open-loop", help="Arm: fuse the make-scenes views, plan once.")] = False,
    config: ConfigOpt = None,
    workers: WorkersOpt = 1,
    shard: ShardOpt = None,
    seed: SeedOpt = 0,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu | cuda (default: cuda if present).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo the records OUT holds when they were made "
                                            "with other settings.")] = False,
):
    """Clutter removal in simulation: detect, grasp, remove, round after round; writes results.json."""
    from cpn_data.batch import parse_shard
    from cpn_eval.clutter import evaluate
    from cpn_eval.detect import DEFAULT_CHECKPOINT, _device
    from cpn_eval.eval_metrics import table

    _unused_checkpoint(scorer, checkpoint)
    try:
        key = "eval.single_trials" if single else "eval.rounds"
        cfg = _config(config, **{"eval.robot": robot, "eval.mode": mode, "eval.num_objects": _counts(num_objects),
                                 key: rounds})
        if scorer == "cpn" and checkpoint is None:
            checkpoint = DEFAULT_CHECKPOINT
        results = evaluate(cfg, objects, _folder(out, "--out"), scorer=scorer,
                           checkpoint=checkpoint if scorer == "cpn" else None,
                           device=_device(device), noise_on=noise, single=single, open_loop=open_loop,
                           workers=workers, shard=parse_shard(shard), seed=seed, overwrite=overwrite)
    except (CpnError, OSError) as exc:
        _fail(exc)
    s = results["summary"]
    if "by_count" in results:
        for line in table(s, results["by_count"]):
            typer.echo(line)
    pace = (f"{s['seconds_per_attempt']} s per attempt" if s["seconds_per_attempt"] is not None
            else "no new attempt in this run")
    typer.echo(f"GSR {s['gsr']}  DR {s['dr']}  ({s['attempts']} attempts, {s['rounds']} rounds, {pace}) "
               f"-> {Path(out) / 'results.json'}")
    failed = s["failed_items"]
    if failed and results["rounds"]:
        typer.echo(f"warning: {len(failed)} round(s) failed, first: {next(iter(failed.values()))}; every reason is "
                   f"in {Path(out) / 'results.json'}", err=True)
    if failed and not results["rounds"]:
        _all_failed(len(failed), f"first: {next(iter(failed.values()))}; every reason is in {Path(out) / 'results.json'}")


def main(argv: Optional[list[str]] = None) -> None:
    """The ``cpn`` entry point (``argv``: the arguments, default ``sys.argv[1:]``): ``app``, with a usage
    mistake (an unknown option, a value out of range, a missing option) as one line on stderr too, exit 2."""
    try:
        code = app(args=argv, prog_name="cpn", standalone_mode=False)
    except typer.Abort:
        typer.echo("aborted", err=True)
        sys.exit(1)
    except typer.TyperException as exc:  # the command line's own errors (a ClickException)
        if type(exc).__name__ == "NoArgsIsHelpError":  # `cpn` or a group alone: its help
            typer.echo(exc.format_message(), err=True)
        else:
            where = f"{exc.ctx.command_path}: " if getattr(exc, "ctx", None) is not None else ""
            typer.echo(f"error: {where}{exc.format_message()}", err=True)
        sys.exit(getattr(exc, "exit_code", 2))
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":  # pragma: no cover
    main()
