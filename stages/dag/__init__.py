"""The DAG's stages: each module declares one stage (name, version, deps, params, outputs, compute)."""
