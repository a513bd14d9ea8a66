"""The one exception type for mistakes a user can fix.

The command line turns a `UserError` into one line on stderr and a non-zero exit,
without a traceback; every other exception is a bug and keeps its traceback.
"""


class UserError(ValueError):
    """A mistake in what the user asked for: bad shape, unknown name, bad file."""
