"""The domain: normal-estimation stages bound to the engine in :mod:`pipeline`."""
