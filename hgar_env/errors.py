"""The one exception type for a bad input: what the ``hgar`` command reports on one line.

``UserError`` is raised wherever a value, a file or a directory the user gave is wrong (an unknown task, a
NaN action, a damaged dataset or checkpoint, a run directory that holds something else); the ``hgar``
command prints its message on one line and exits with status 2. Any other exception is a bug of the
library and keeps its traceback. It is a ``ValueError`` (and ``MissingInputError`` a ``FileNotFoundError``)
so that Python callers that catch those keep working.
"""


class UserError(ValueError):
    """A bad input from the user, named with what is valid."""


class MissingInputError(UserError, FileNotFoundError):
    """A file or directory the user named does not exist."""
