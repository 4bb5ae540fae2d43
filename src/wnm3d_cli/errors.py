"""One exception type for every problem a user can fix (bad flag, bad file, bad recipe).

Library code raises :class:`UserError`; the command layer turns it into a one-line message and
exit code 2. Anything else escaping is a bug and keeps its traceback.
"""


class UserError(Exception):
    """A problem with the user's input, reported as one line without a traceback."""
