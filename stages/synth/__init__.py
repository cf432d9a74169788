"""PCPNet-protocol point-cloud generation from meshes and procedural shapes."""

GENERATOR_VERSION = 1
"""Enters the key of every generated cloud: bump it when anything under stages/synth could change a cloud."""
