"""The ``cpn`` command line: parse options, load the config, call one function.

Each command's logic lives in a library function that takes the config, so
tests can call it without the CLI.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from cpn_data.config import Config, load_config, override
from cpn_data.errors import CpnError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Contact-Point Network: grasp labels, scenes, training, detection, evaluation.")

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", help="TOML profile (default configs/default.toml).")]
WorkersOpt = Annotated[int, typer.Option("--workers", min=1, help="Local worker processes.")]
ShardOpt = Annotated[Optional[str], typer.Option("--shard", help="Run only shard I of N ('I/N').")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Random seed; item k uses default_rng([seed, k]).")]
ObjectsOpt = Annotated[str, typer.Option("--objects", help="Built-in set (primitives, procedural, "
                                          "procedural-train, procedural-test) or a folder of meshes/URDFs.")]


def _fail(exc: Exception) -> None:
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(2)


def _config(path: Optional[Path], **settings) -> Config:
    return override(load_config(path), **settings)


def _print_summary(summary: dict) -> None:
    typer.echo(json.dumps(summary, indent=1))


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
    except CpnError as exc:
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
):
    """Repair, subdivide and label object meshes with antipodal contact pairs."""
    from cpn_data.batch import parse_shard
    from cpn_data.labels import label_meshes

    try:
        cfg = _config(config, **{"objects.scale": scale, "labels.max_pairs": max_pairs, "labels.png": png})
        summary = label_meshes(cfg, objects, out, workers=workers, shard=parse_shard(shard), seed=seed,
                               limit=limit)
    except CpnError as exc:
        _fail(exc)
    _print_summary(summary)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
