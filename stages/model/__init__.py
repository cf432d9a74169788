"""The two-branch normal network with its QSTN, and its losses (docs/method.md §3), in pure torch; their settings
(``config``: NetworkConfig, LossConfig) without torch, so that a plan or a command's start-up need not import it."""
