"""PCPNet-protocol point-cloud generation from meshes and procedural shapes."""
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
    """What, besides its settings, decides a generated cloud: the code version and each geometry library's version."""
    return {"version": GENERATOR_VERSION, **{name: metadata.version(name) for name in GEOMETRY_LIBRARIES}}
