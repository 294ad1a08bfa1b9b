"""User-facing errors.

Every problem with a user's input (a path, a file, a data spec, a config) is raised as
:class:`DataError`, whose message is one line naming the file and the problem. The CLIs catch it,
print ``error: <message>`` to stderr and exit with status 2, so users never see a traceback from
deep inside numpy or torch for a bad file. A training run that diverges (``FloatingPointError`` from
``inference.fit``) is printed the same way and exits with status 1.
"""
from __future__ import annotations

import functools
import sys


class DataError(ValueError):
    """A problem with user input; the message is one line naming the file and the problem."""


def cli_errors(main):
    """Decorate a CLI ``main(argv)``: turn :class:`DataError` into one line on stderr and exit 2, a
    ``FloatingPointError`` (diverged training) into one line and exit 1."""

    @functools.wraps(main)
    def wrapped(argv=None):
        try:
            return main(argv)
        except (DataError, FloatingPointError) as err:  # bad input; training diverged (inference.fit)
            print(f"error: {err}", file=sys.stderr)
            raise SystemExit(2 if isinstance(err, DataError) else 1) from None
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise SystemExit(130) from None

    return wrapped
