"""The autopilot's error type (kept apart so the CLI can name it without importing torch)."""


class PolicyError(RuntimeError):
    """A policy checkpoint is missing, unreadable, or does not fit what it is asked to do."""
