"""The engine: stages, units, content keys, atomic zarr stores and a dask runner. Knows nothing about normals.

The notebook API lives in :mod:`pipeline.api`; the command line in :mod:`pipeline.cli`.
"""
