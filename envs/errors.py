"""The CLIs' user-facing error (no gymnasium, no torch): envs, training, tools and clients raise it."""


class UsageError(Exception):
    """A mistake in what the user asked for; a CLI prints it on one line and exits with code 2."""
