"""Trajectory predictors behind one interface (see :mod:`trajbackdoor.models.base`)."""
