"""Training from the cache: the sample stream, the trainer and its profiles."""
