"""Errors the ``gssc`` sub-commands raise for ``clients.cli.main`` to report.

A sub-command's ``run(args)`` returns 0 when its job succeeded and 1 when the job ran and failed (a gate
or a check that did not pass, frames that kept failing). Bad usage or bad input (a flag value out of
range, a missing or malformed input file, a model of the wrong kind) raises :class:`UsageError`
instead: ``main`` prints it as one line ``gssc <command>: <message>`` on stderr and exits 2.
"""

from __future__ import annotations


class UsageError(Exception):
    """Bad usage or bad input of a sub-command: the message is printed after ``gssc <command>: ``, exit 2."""
