"""The error of the environment registry and its suites (its own module, so both can import it)."""


class EnvError(ValueError):
    """An unknown task, a bad option, or a missing optional dependency."""
