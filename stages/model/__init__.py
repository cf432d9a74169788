"""The two-branch normal network with its QSTN, and its losses (method.md §3), in pure torch."""
