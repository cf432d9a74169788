"""The two-branch normal network with its QSTN, and its losses (docs/method.md §3), in pure torch."""
