"""``normals denoise CLOUD``: a user's cloud denoised by its normals (stages/ops/denoise.py, docs/method.md §11).

The normals come as ``normals estimate`` makes them, with its readers, writers and refusals: PCA over the k nearest
neighbours, or a trained network (``--method model``: the shipped one, or ``--checkpoint FILE``). They are then
filtered and the points moved to agree with them; the output holds the moved points and the filtered normals.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.cli import Command
from pipeline.errors import InputError, SetupError
from pipeline.files import refuse_overwriting
from stages.commands.estimate import chosen_model, read_planar_cloud, report_planeless
from stages.formats.cloud_io import input_help, output_files, output_help, output_suffixes, write_normals
from stages.ops.denoise import denoise_points
from stages.ops.estimate import estimate_normals_checked
from stages.training.inference import cloud_normals


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cloud", type=Path, help=input_help())
    parser.add_argument("--method", choices=("pca", "model"), default="pca",
                        help="the normals the denoising follows: PCA, or a trained network ('model': the shipped "
                             "pretrained one unless --checkpoint)")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="a model file from `normals export-model` for --method model (default: the shipped one)")
    parser.add_argument("--k", type=int, default=112, help="PCA neighbours per point, itself included (default 112)")
    parser.add_argument("--neighbours", type=int, default=32,
                        help="neighbours of the filtering and the position update (default 32)")
    parser.add_argument("--rounds", type=int, default=2, help="filter-then-move rounds (default 2)")
    parser.add_argument("--normal-iterations", type=int, default=2, help="normal filtering passes a round (default 2)")
    parser.add_argument("--position-iterations", type=int, default=20, help="position steps a round (default 20)")
    parser.add_argument("--shrink", type=float, default=0.3,
                        help="singular values (normalised) below this are removed from each normal matrix (0.3)")
    parser.add_argument("--sigma", type=float, default=0.35,
                        help="normal similarity of the bilateral step and the position weights (0.35: 1/e at 36°)")
    parser.add_argument("--step", type=float, default=0.5, help="position step size in (0, 1] (default 0.5)")
    parser.add_argument("--strict", action="store_true",
                        help="refuse a cloud where some point's k neighbours have no plane (as `normals estimate`)")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"output {output_help(points=True)}; default CLOUD.denoised.ply")


def _check(args: argparse.Namespace) -> Path:
    """The output path, once every option is one some cloud could take (usage errors, before the cloud is read)."""
    if args.checkpoint is not None and args.method != "model":
        raise SetupError("--checkpoint FILE goes with --method model")
    if args.method == "pca" and args.k < 3:
        raise SetupError(f"--k {args.k}: --method pca needs k >= 3")
    if args.neighbours < 2:
        raise SetupError(f"--neighbours {args.neighbours}: must be >= 2")
    for flag, value in (("--rounds", args.rounds), ("--normal-iterations", args.normal_iterations),
                        ("--position-iterations", args.position_iterations), ("--shrink", args.shrink)):
        if value < 0:
            raise SetupError(f"{flag} {value}: must be >= 0")
    if not 0 < args.step <= 1 or args.sigma <= 0:
        raise SetupError(f"--step {args.step} must be in (0, 1] and --sigma {args.sigma} above 0")
    out = args.out or args.cloud.with_name(args.cloud.stem + ".denoised.ply")
    if out.is_dir():
        raise SetupError(f"--out {out}: is a directory (expected a file name)")
    if not out.parent.is_dir():
        raise SetupError(f"--out {out}: folder {out.parent} does not exist")
    suffixes = output_suffixes(points=True)  # a denoised cloud is its points
    if out.suffix.lower() not in suffixes:
        raise SetupError(f"--out {out}: unknown output format {out.suffix!r} (use {', '.join(suffixes)})")
    refuse_overwriting(output_files(out), [args.cloud])
    return out


def cmd_denoise(args: argparse.Namespace, ws: None) -> int:
    out = _check(args)
    model = chosen_model(args)
    points = read_planar_cloud(args.cloud)
    if args.neighbours > len(points):
        raise InputError(f"{args.cloud}: --neighbours {args.neighbours} exceeds its {len(points)} points")
    try:
        if model:
            normals = cloud_normals(points, model)
        else:
            normals, planeless = estimate_normals_checked(points, "pca", args.k)
            if planeless.any():
                report_planeless(args, planeless)
    except ValueError as exc:
        raise InputError(f"{args.cloud}: {exc}") from None
    result = denoise_points(points, normals, k=args.neighbours, rounds=args.rounds,
                            normal_iterations=args.normal_iterations, shrink=args.shrink,
                            position_iterations=args.position_iterations, step=args.step, sigma=args.sigma)
    files = write_normals(out, result.points, result.normals.astype("float32"), protect=(args.cloud,))
    how = model.label if model else f"pca, k={args.k}"
    print(f"{len(points)} points denoised ({how} normals, {args.rounds} rounds over {args.neighbours} neighbours) "
          f"-> {', '.join(map(str, files))}", file=sys.stdout)
    return 0


# a file in, a file out: no cache, no manifest, no dataset (and so no workspace)
COMMANDS = (Command("denoise", "denoise your own point cloud by its normals (PCA or a trained model)", _args,
                    cmd_denoise, cache=False, manifests=False),)
