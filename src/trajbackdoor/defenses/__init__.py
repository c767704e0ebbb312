"""Defenses against trajectory backdoors: data-side (off-road, clustering) and training-side (masking noise)."""
