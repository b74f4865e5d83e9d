"""The one error type a user can cause.

Every problem a user can fix (a bad STL, a bad config key, a corrupt catalog, an unreadable frame)
raises :class:`TacpatError` with a message that names the input and says what to do. The CLI prints
the message and exits with status 2 instead of showing a traceback.
"""

from __future__ import annotations


class TacpatError(Exception):
    """A user-fixable problem: the message names the input and the fix."""
