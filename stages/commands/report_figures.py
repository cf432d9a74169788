"""The report commands' figures: the PGP curves by column and the error maps, each drawn again only when what it
shows changed (a digest of its inputs kept in a PNG text chunk), with matplotlib's non-interactive backend."""
from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.keys import canonical_json
from stages.commands.report_tables import Evaluated, run_missing

# the PNG text chunk a figure's input digest is kept in
DIGEST_KEY = "normals-inputs"


def pyplot():
    """matplotlib.pyplot on the Agg backend (imported on first use: a command's start-up does not load it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def png_text(path: Path, keyword: str) -> str | None:
    """The value of the ``tEXt`` chunk ``keyword`` of the PNG file at ``path`` (None: no file, no such chunk)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    offset = 8  # the PNG signature
    while offset + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[offset:offset + 8])
        body = data[offset + 8:offset + 8 + length]
        if kind == b"tEXt" and body.split(b"\0", 1)[0] == keyword.encode("latin-1"):
            return body.split(b"\0", 1)[1].decode("latin-1")
        if kind == b"IDAT":  # text chunks that matter come before the image data
            return None
        offset += 12 + length
    return None


def figure_digest(*inputs: Any) -> str:
    """sha256 of the canonical JSON of what a figure is drawn from (store keys, titles, choices)."""
    return hashlib.sha256(canonical_json(list(inputs)).encode()).hexdigest()


def plot_pgp(blocks: Sequence[tuple[str | None, list[Any], Sequence[str]]], path: Path, title: str,
             digest: str | None = None) -> None:
    """One row of subplots per block (its name, None for a single dataset's report; its ``tables`` stores; its
    columns): the mean PGP curve per column and method, a (shape, method) met in several of a block's stores drawn
    once. ``digest`` is kept in the file's text chunk ``DIGEST_KEY``."""
    plt = pyplot()
    width = max(len(columns) for _, _, columns in blocks)
    fig, grid = plt.subplots(len(blocks), width, figsize=(3.2 * width, 3.2 * len(blocks)), sharey=True,
                             squeeze=False)
    for axes, (name, tables_sets, columns) in zip(grid, blocks):
        thresholds = tables_sets[0].attrs["thresholds"]
        pairs = [(t.attrs, t["method"], t["shape"], t["pgp"]) for t in tables_sets]
        for axis, column in zip(axes, columns):
            curves: dict[str, list[np.ndarray]] = {}
            seen: set[tuple[str, str]] = set()
            for attrs, method_ids, shape_ids, pgp in pairs:
                for m, s, curve in zip(method_ids, shape_ids, pgp):
                    shape, method = attrs["shapes"][s], attrs["methods"][m]
                    if column in attrs["columns"][shape] and (shape, method) not in seen:
                        seen.add((shape, method))
                        curves.setdefault(method, []).append(curve)
            for method, values in curves.items():
                axis.plot(thresholds, np.mean(values, axis=0), label=method)
            axis.set_title(column)
            axis.set_xlabel("angle threshold (degrees)")
            axis.grid(alpha=0.3)
        for axis in axes[len(columns):]:  # a block with fewer columns than the widest leaves its row's rest empty
            axis.set_visible(False)
        ylabel = "PGP (fraction of good points)"
        axes[0].set_ylabel(ylabel if name is None else f"{name}\n{ylabel}")
        axes[len(columns) - 1].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={DIGEST_KEY: digest} if digest else None)
    plt.close(fig)


def plot_error_map(points: np.ndarray, errors: np.ndarray, path: Path, title: str, digest: str | None = None) -> None:
    """points (P,3) coloured by errors (P,) degrees, 0..45 clipped, seen from two sides."""
    plt = pyplot()
    fig = plt.figure(figsize=(9, 4.2))
    for i, azim in enumerate((30, 210)):
        axis = fig.add_subplot(1, 2, i + 1, projection="3d")
        art = axis.scatter(*points.T, c=np.clip(errors, 0, 45), cmap="inferno", vmin=0, vmax=45, s=2)
        axis.view_init(elev=20, azim=azim)
        axis.set_axis_off()
        axis.set_box_aspect(np.ptp(points, axis=0) + 1e-9)
    fig.colorbar(art, ax=fig.axes, shrink=0.7, label="unoriented error (degrees)")
    fig.suptitle(title)
    fig.savefig(path, dpi=110, metadata={DIGEST_KEY: digest} if digest else None)
    plt.close(fig)


def error_maps(ws: Any, name: str, evaluated: Evaluated, folder: Path, maps: int,
               prefix: str = "errors_") -> list[Path]:
    """<prefix><shape>.png for the first ``maps`` test shapes: the second row's unoriented errors (the first when
    there is one row); a figure whose inputs are unchanged is not drawn again."""
    shapes = evaluated.shapes[:maps]
    if not shapes:
        return []
    keys = {(i.unit.stage, i.unit.member): i.key for i in evaluated.plan}
    attrs = evaluated.tables.attrs
    written, todo = [], []
    for shape in shapes:
        labels = [attrs["methods"][m] for m, s in zip(evaluated.tables["method"], evaluated.tables["shape"])
                  if attrs["shapes"][s] == shape]
        method = labels[min(1, len(labels) - 1)]
        path = folder / f"{prefix}{shape}.png"
        digest = figure_digest("errors", keys[("evaluate", shape)], keys[("source", shape)], method)
        written.append(path)
        if png_text(path, DIGEST_KEY) != digest:
            todo.append((shape, method, path, digest))
    if todo:
        # the lazy plan of the tables skips a missing intermediate store, so this plan makes them its targets
        plan = ws.plan([name], only=["evaluate", "source"], params=evaluated.params)
        run_missing(ws, plan)
        stores = ws.open_many("evaluate", name, [t[0] for t in todo], plan=plan)
        sources = ws.open_many("source", name, [t[0] for t in todo], plan=plan)
        for shape, method, path, digest in todo:
            store, source = stores[shape], sources[shape]
            errors = store["unoriented"][store.attrs["methods"].index(method)]
            plot_error_map(source["points"][source["pidx"]], errors, path,
                           f"{shape}: {method}, RMSE {store.attrs['rmse'][method]:.2f}°", digest)
    return written
