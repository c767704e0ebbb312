"""Command modules of the CLI; each defines ``register(app)`` (see :mod:`trajbackdoor.cli`)."""
