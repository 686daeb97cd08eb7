"""The planner's exception classes (user errors carry a one-line message)."""


class PlannerError(Exception):
    """Base class: an expected failure with a one-line, user-facing message."""


class ConfigError(PlannerError):
    """A configuration file or value is invalid (names file, field, value, range)."""


class DesignConditionError(PlannerError):
    """F_N(s_T, u_T) != 0: the requested release state does not release the pole."""


class InfeasibleProblemError(PlannerError):
    """Ipopt found no solution of the throw problem (65)."""


class VerificationError(PlannerError):
    """The plan's inputs, re-integrated, miss the planned final state."""


class PlanFileError(PlannerError):
    """A plan file is malformed (names the file and the field)."""
