"""Training a predictor (Lightning, resumable), its run folder and config, and predicting with a run."""
