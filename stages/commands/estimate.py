"""``normals estimate CLOUD``: normals for a user's own cloud by PCA or n-jet over its k nearest neighbours, or by
a trained network (``--method model``: the shipped pretrained one, or ``--checkpoint FILE``;
stages/training/inference.py), with a progress bar for large clouds. The help and the result line state the
method's measured accuracy from the shipped model's card (stages/pretrained), so a user can choose knowingly.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.cli import Command
from pipeline.errors import InputError, SetupError
from pipeline.files import refuse_overwriting
from stages.formats.cloud_io import OUTPUT_SUFFIXES, input_help, output_files, output_help, read_cloud, write_normals
from stages.formats.model_file import load_model_file
from stages.ops.baselines import MAX_JET_DEGREE, jet_coefficient_count
from stages.ops.estimate import BLOCK, estimate_normals_checked
from stages.ops.orient_mst import orient_mst
from stages.ops.pca import cloud_degeneracy
from stages.training.inference import cloud_normals


def accuracy_class(method: str, k: int | None = None) -> str:
    """What the shipped card measured for ``method`` ('model': the pretrained network; 'pca' at ``k`` = 112, the
    k the card's PCA row uses), e.g. ``Average RMSE 15.0° on synth, 16.7° on meshes``; '' if not measured."""
    from stages import pretrained

    try:
        card = pretrained.card(pretrained.DEFAULT)
    except SetupError:
        return ""
    key = "network" if method == "model" else f"pca_k{k}" if method == "pca" else None
    figures = [f"{values[key]:.1f}° on {where}" for where, values in card.accuracy.items() if key in values]
    return f"Average RMSE {', '.join(figures)}" if figures else ""


def _args(parser: argparse.ArgumentParser) -> None:
    model, pca = accuracy_class("model"), accuracy_class("pca", 112)
    measured = f" (measured: {model}; PCA at k=112: {pca}; see stages/pretrained/MODEL_CARD.md)" if model else ""
    parser.add_argument("cloud", type=Path, help=input_help())
    parser.add_argument("--method", choices=("pca", "jet", "model"), default="pca",
                        help="'model': a trained network, the shipped pretrained one unless --checkpoint" + measured)
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="a model file from `normals export-model` for --method model (default: the shipped one)")
    parser.add_argument("--k", type=int, default=112, help="neighbours per point, itself included (default 112)")
    parser.add_argument("--degree", type=int, default=2, help="jet degree (default 2)")
    parser.add_argument("--orient", choices=("mst", "neural_gf"), default=None,
                        help="orient the normals consistently: Hoppe's MST, or the sign of a neural gradient field "
                             "(CPU profile, about a minute per 100k points)")
    parser.add_argument("--strict", action="store_true",
                        help="refuse a cloud where some point's k neighbours have no plane (they coincide or lie on "
                             "one line; without it such points are counted in one warning line)")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"output {output_help()}; default CLOUD.normals.ply")


def _check_sizes(args: argparse.Namespace) -> None:
    """Refuse a --k or --degree that no cloud could take (a usage error, before the cloud is read); a k beyond the
    cloud's size is the cloud's fault and is refused once it is read."""
    if not 1 <= args.degree <= MAX_JET_DEGREE:
        raise SetupError(f"--degree {args.degree}: must be in [1, {MAX_JET_DEGREE}]")
    lowest = {"pca": 3, "jet": jet_coefficient_count(args.degree)}.get(args.method)
    if lowest is not None and args.k < lowest:
        raise SetupError(f"--k {args.k}: --method {args.method}"
                         + (f" at --degree {args.degree}" if args.method == "jet" else "") + f" needs k >= {lowest}")


def chosen_model(args: argparse.Namespace):
    """The network of ``--method model`` (``--checkpoint`` or the shipped one), or None for another method."""
    if args.method != "model":
        return None
    from stages import pretrained

    return load_model_file(args.checkpoint or pretrained.card(pretrained.DEFAULT).verified_file())


def read_planar_cloud(path: Path):
    """The cloud (N,3) at ``path``, refused (InputError) where no plane fits the whole of it: every normal of such a
    cloud would be arbitrary, and a written file of them reads as valid to whatever consumes it next."""
    points = read_cloud(path)
    degenerate = cloud_degeneracy(points)
    if degenerate is not None:
        raise InputError(f"{path}: {degenerate}: no plane fits it, so normals are undefined")
    return points


def report_planeless(args: argparse.Namespace, planeless) -> None:
    """Refuse (``--strict``) or flag in one stderr line the points whose neighbourhood has no plane: their normals
    are some unit vector orthogonal to the neighbourhood's line (any where its points coincide), valid-looking and
    meaningless."""
    count, first = int(planeless.sum()), int(planeless.argmax())
    problem = (f"{args.cloud}: {count} of {len(planeless)} points (the first: point {first}) have {args.k} nearest "
               "neighbours that coincide or lie on one line: no plane fits them, so their normals are arbitrary")
    if args.strict:
        raise InputError(problem)
    print(f"normals: warning: {problem} (written anyway; --strict refuses)", file=sys.stderr)


def cmd_estimate(args: argparse.Namespace, ws: None) -> int:
    from rich.console import Console
    from rich.progress import Progress

    if args.checkpoint is not None and args.method != "model":
        raise SetupError("--checkpoint FILE goes with --method model")
    _check_sizes(args)
    out = args.out or args.cloud.with_name(args.cloud.stem + ".normals.ply")
    # checked before the work, so a bad --out does not cost the whole estimate
    if out.is_dir():
        raise SetupError(f"--out {out}: is a directory (expected a file name)")
    if not out.parent.is_dir():
        raise SetupError(f"--out {out}: folder {out.parent} does not exist")
    if out.suffix.lower() not in OUTPUT_SUFFIXES:
        raise SetupError(f"--out {out}: unknown output format {out.suffix!r} (use {', '.join(OUTPUT_SUFFIXES)})")
    refuse_overwriting(output_files(out), [args.cloud])
    model = chosen_model(args)
    points = read_planar_cloud(args.cloud)
    err = Console(stderr=True)
    with Progress(console=err, disable=not err.is_terminal or len(points) <= BLOCK) as progress:
        task = progress.add_task(model.label if model else f"{args.method} k={args.k}", total=len(points))
        advance = lambda n: progress.advance(task, n)  # noqa: E731
        try:
            if model:
                normals, planeless = cloud_normals(points, model, on_block=advance), None
            else:
                normals, planeless = estimate_normals_checked(points, args.method, args.k, args.degree,
                                                              on_block=advance)
        except ValueError as exc:
            raise InputError(f"{args.cloud}: {exc}") from None
    if planeless is not None and planeless.any():
        report_planeless(args, planeless)
    if args.orient == "mst":
        normals = orient_mst(points, normals)
    elif args.orient == "neural_gf":
        from stages.training.neural_field import NeuralGFConfig, orient_neural_gf

        normals = orient_neural_gf(points, normals, NeuralGFConfig.cpu())
    files = write_normals(out, points, normals, protect=(args.cloud,))
    measured = accuracy_class(args.method, args.k) if args.checkpoint is None else ""
    how = (model.label if model else f"{args.method}, k={args.k}") + (
        f", oriented by {args.orient}" if args.orient else ", unoriented") + (
        f"; measured {measured}" if measured else "")
    print(f"{len(points)} normals ({how}) -> {', '.join(map(str, files))}", file=sys.stdout)
    return 0


# a file in, a file out: no cache, no manifest, no dataset (and so no workspace)
COMMANDS = (Command("estimate", "normals for your own point cloud (PCA, n-jet or a trained model)", _args, cmd_estimate,
                    cache=False, manifests=False),)
