"""PCPNet-protocol point-cloud generation from meshes and procedural shapes."""
import functools
from collections.abc import Callable
from importlib import metadata

__all__ = ["GENERATOR_VERSION", "GEOMETRY_LIBRARIES", "generator_identity"]

GENERATOR_VERSION = 1
"""Enters the key of every generated cloud: bump it when anything under stages/synth could change a cloud."""

GEOMETRY_LIBRARIES = ("manifold3d", "trimesh", "numpy")
"""Distributions whose version can change a cloud's bytes: manifold3d's booleans, extrusions and revolutions
(4.0.0 gives other triangles than 3.5.5, or the same ones in another order), trimesh's mesh reading and creation,
and numpy's Generator streams (``choice``, ``standard_normal``), which numpy does not promise to keep across
versions."""


def generator_identity() -> dict[str, int | str]:
    """What, besides its settings, decides a generated cloud: the code version and each geometry library's version.
    A fresh dict each call; the versions are looked up once per process (each metadata lookup scans sys.path)."""
    return {"version": GENERATOR_VERSION, **_versions(metadata.version)}


@functools.cache
def _versions(lookup: Callable[[str], str]) -> dict[str, str]:
    """{library: version} by ``lookup``, remembered per lookup function (a test swaps ``metadata`` for its own)."""
    return {name: lookup(name) for name in GEOMETRY_LIBRARIES}
