"""The one error class for what a user can fix: a bad config, input file, option or command order.

``histscene`` prints a ``HistsceneError`` as one line and exits 2; any other exception is a bug and keeps its
traceback. It is a ``ValueError`` so that callers that catch ``ValueError`` keep working. Raise it (or a
subclass: ``ConfigError``, ``PredictionsError``, ``ImageError``, ``SourceError`` ...) with a message that names
the file, the entry and the field.
"""

from __future__ import annotations


class HistsceneError(ValueError):
    """An error meant for the user: printed without a traceback, exit code 2."""
