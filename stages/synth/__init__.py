"""PCPNet-protocol point-cloud generation from meshes and procedural shapes."""
