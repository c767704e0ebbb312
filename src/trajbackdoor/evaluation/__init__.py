"""Metrics and the evaluation protocols: backdoor, learning curve, sensitivity, memorisation."""
