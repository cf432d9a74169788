"""Dataset kinds, one module each (``pcpnet_dir``, ``generated`` with ``mesh_dir``), on ``base.DatasetKind``;
``stages.datasets`` registers them."""
