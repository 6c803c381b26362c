"""The three services (synth, train, infer): thin shells over the shared core."""
