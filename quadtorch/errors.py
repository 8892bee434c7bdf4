"""Exceptions raised by quadtorch."""


class ConfigError(ValueError):
    """An invalid configuration value; the message starts with the offending key."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}")


class NonFiniteError(FloatingPointError):
    """A NaN or Inf reached the simulator (an action, a state or a given reset state)."""
