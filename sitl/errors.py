"""The SITL's exception classes (user errors carry a one-line message)."""


class SitlError(Exception):
    """Base class: an expected failure with a one-line, user-facing message."""
