"""What every step shares: the project's errors, geometry, and atomic file writing."""
