"""The service's log settings as Triton's logging extension names them (``GET/POST /v2/logging``, the
gRPC ``LogSettings`` RPC), read from and written to Python's ``logging`` at run time.

Python's logging level is a threshold (a level logs every more severe record too), so Triton's
switches are the threshold seen from each severity:

- ``log_error``, ``log_warning``, ``log_info`` (bool): whether records of that severity are logged;
- ``log_verbose_level`` (uint): above 0, debug records are logged too;
- ``log_level`` (gssc's own, spelled as the ``log_level`` setting): the threshold itself, ``debug``,
  ``info``, ``warning``, ``error`` or ``critical`` (every switch off: only the records the service
  writes as it fails);
- ``log_file`` (``""``: the service logs to stderr, as it was started) and ``log_format``
  (``"default"``: the format it was started with) are read-only: another value is refused.

An update names some settings; the threshold becomes the one nearest the current threshold that
keeps them as named, and the switches not named follow it (``log_verbose_level`` 1 from ``warning``
turns ``log_info`` on too; ``log_warning`` false from ``info`` turns ``log_info`` off). Switches no
threshold can give together (``log_warning`` false, ``log_info`` true) are refused naming both. The level is applied to the root logger (every logger of the service) and to
uvicorn's own loggers, which uvicorn gives a level of their own.
"""

from __future__ import annotations

import itertools
import logging
from typing import Any

from service.errors import BadInput
from service.parameters import short

LOGGERS = ("", "uvicorn", "uvicorn.error", "uvicorn.access")
"""The loggers whose level the settings set: the root (every logger of ours inherits it) and uvicorn's."""
MAX_VERBOSE = 2**32 - 1  # log_verbose_level is a uint32 in Triton's protocol
LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
    "critical": logging.CRITICAL,
}
SWITCHES = ("log_verbose_level", "log_info", "log_warning", "log_error")  # least severe first
SWITCH_LEVELS = dict(zip(SWITCHES, (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR)))
"""The severity each switch stands for: it is on while the threshold is at most that level."""
READ_ONLY = {"log_file": ("", "the service logs to stderr"), "log_format": ("default", "its format is fixed at start")}
SETTINGS = ("log_file", "log_info", "log_warning", "log_error", "log_verbose_level", "log_format", "log_level")

logger = logging.getLogger(__name__)


def _level_name(level: int) -> str:
    for name, value in LEVELS.items():
        if level <= value:
            return name
    return "critical"


class LogSettings:
    """Triton's log settings over the process's ``logging`` (it is global: one such object a process
    would do, but each app holds its own, as it holds its own metrics)."""

    def __init__(self, loggers: tuple[str, ...] = LOGGERS):
        self.loggers = loggers
        self._verbose = 1  # the verbose level last asked for, reported while debug records are logged

    def level(self) -> int:
        """The threshold now: the root logger's (the first of :attr:`loggers`)."""
        return logging.getLogger(self.loggers[0]).getEffectiveLevel()

    def current(self) -> dict[str, Any]:
        level = self.level()
        return {
            "log_file": "",
            "log_info": level <= logging.INFO,
            "log_warning": level <= logging.WARNING,
            "log_error": level <= logging.ERROR,
            "log_verbose_level": self._verbose if level <= logging.DEBUG else 0,
            "log_format": "default",
            "log_level": _level_name(level),
        }

    def update(self, changes: dict[str, Any]) -> dict[str, Any]:
        """Apply ``changes`` (setting -> value, values as JSON carries them); the settings after it.
        400 naming the setting for an unknown one, a value of the wrong type or out of range, a
        read-only one changed, or switches no threshold can give."""
        unknown = sorted(set(changes) - set(SETTINGS))
        if unknown:
            raise BadInput(f"unknown log settings {short(unknown)}; known: {', '.join(SETTINGS)}")
        for name, (fixed, why) in READ_ONLY.items():
            if name in changes and changes[name] != fixed:
                raise BadInput(f"{name} must be {fixed!r} ({why}), got {short(changes[name])}")
        if "log_level" in changes:
            given = sorted(set(changes) & set(SWITCHES))
            if given:
                raise BadInput(f"log_level sets {', '.join(SWITCHES)} itself; send it or {', '.join(given)}, not both")
            name = changes["log_level"]
            if not isinstance(name, str) or name.lower() not in LEVELS:
                raise BadInput(f"log_level must be one of {', '.join(LEVELS)}, got {short(name)}")
            level = LEVELS[name.lower()]
            verbose = self._verbose
        else:
            level, verbose = self._level_of_switches(changes)
        for name in self.loggers:
            logging.getLogger(name).setLevel(level)
        self._verbose = verbose or self._verbose
        logger.info("log level set to %s", _level_name(level))
        return self.current()

    def _level_of_switches(self, changes: dict[str, Any]) -> tuple[int, int]:
        """(threshold, verbose level) for ``changes``: the threshold nearest the current one that keeps
        every switch named on and every switch named off (the others follow it: turning verbose on from
        ``warning`` turns info on too); 400 when none does."""
        wanted: dict[str, bool] = {}
        for name in SWITCHES:
            if name not in changes:
                continue
            value = changes[name]
            if name == "log_verbose_level":
                if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= MAX_VERBOSE:
                    raise BadInput(f"log_verbose_level must be an integer in 0..{MAX_VERBOSE}, got {short(value)}")
            elif not isinstance(value, bool):
                raise BadInput(f"{name} must be true or false, got {short(value)}")
            wanted[name] = bool(value)
        for less, more in itertools.combinations(SWITCHES, 2):  # less severe first
            if wanted.get(less) is True and wanted.get(more) is False:
                raise BadInput(
                    f"{more} off with {less} on: the service's log level is a threshold (a level logs every "
                    f"more severe record too); send {more} on, or {less} off as well"
                )
        current = self.level()
        fits = [
            level
            for level in LEVELS.values()
            if all((level <= SWITCH_LEVELS[name]) == on for name, on in wanted.items())
        ]
        level = min(fits, key=lambda candidate: (abs(candidate - current), candidate))
        verbose = changes.get("log_verbose_level", self._verbose)
        return level, int(verbose) if level <= logging.DEBUG else 0
