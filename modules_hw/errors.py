"""The root of every error that is reported to the user as a one-line message.

Every package's typed errors derive from :class:`RobotdError` (usually
together with a builtin such as ``ValueError``), so the CLI can report
them cleanly while real bugs still show a traceback.
"""

from __future__ import annotations


class RobotdError(Exception):
    """An error with a message that tells the user what is wrong and what to do."""
