"""The error family for user mistakes.

Every mistake a user can make with their input (a bad parameter, an unreadable photo, an outline
that crosses itself) raises :class:`WiltfitError`, a ``ValueError``. The command line turns these
into one line on stderr and exit status 2; anything else is a bug and may show a traceback.
"""


class WiltfitError(ValueError):
    """A problem with the input that the user can fix; the message names the problem."""
