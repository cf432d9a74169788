"""The CLI commands beyond the engine's own, and the stores' inspectors: they orchestrate stages, never the reverse."""
