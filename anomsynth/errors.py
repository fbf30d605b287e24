"""One exception type for problems a user can fix (bad file, bad setting).

Interfaces (CLI, app) catch :class:`AnomsynthError` and show its one-line message;
anything else is a bug and keeps its traceback.
"""


class AnomsynthError(ValueError):
    """A user-facing error whose message is one line that names the problem."""
