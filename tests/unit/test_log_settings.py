"""Triton's log switches over Python's threshold (service/log_settings.py), on a logger of the test's
own: a switch named keeps its value, the threshold moves as little as it must, the others follow it."""

from __future__ import annotations

import logging

import pytest

from service.errors import BadInput
from service.log_settings import LogSettings

NAME = "gssc-test-log-settings"


@pytest.fixture
def logs():
    logger = logging.getLogger(NAME)
    logger.setLevel(logging.INFO)
    yield LogSettings(loggers=(NAME,))
    logger.setLevel(logging.NOTSET)


@pytest.mark.parametrize(
    "start, changes, level",
    [
        (logging.INFO, {"log_verbose_level": 1}, logging.DEBUG),
        (logging.ERROR, {"log_verbose_level": 1}, logging.DEBUG),  # verbose logs everything more severe too
        (logging.DEBUG, {"log_verbose_level": 0}, logging.INFO),
        (logging.DEBUG, {"log_info": False}, logging.WARNING),  # info off takes debug with it
        (logging.INFO, {"log_warning": False}, logging.ERROR),
        (logging.WARNING, {"log_error": False}, logging.CRITICAL),
        (logging.CRITICAL, {"log_info": True}, logging.INFO),
        (logging.INFO, {"log_info": True, "log_warning": True}, logging.INFO),  # already so: no change
        (logging.WARNING, {"log_level": "debug"}, logging.DEBUG),
        (logging.DEBUG, {"log_level": "ERROR"}, logging.ERROR),
    ],
)
def test_the_level_moves_to_the_nearest_threshold_that_keeps_what_was_asked(logs, start, changes, level):
    logging.getLogger(NAME).setLevel(start)
    settings = logs.update(changes)
    assert logging.getLogger(NAME).level == level
    expected = {
        "log_info": level <= logging.INFO,
        "log_warning": level <= logging.WARNING,
        "log_error": level <= logging.ERROR,
    }
    assert {k: settings[k] for k in expected} == expected
    assert (settings["log_verbose_level"] > 0) == (level <= logging.DEBUG)


def test_the_verbose_level_asked_for_is_the_one_reported(logs):
    assert logs.update({"log_verbose_level": 5})["log_verbose_level"] == 5
    assert logs.update({"log_info": True})["log_verbose_level"] == 5  # still debug
    assert logs.update({"log_verbose_level": 0})["log_verbose_level"] == 0


@pytest.mark.parametrize(
    "changes",
    [
        {"log_info": True, "log_warning": False},
        {"log_verbose_level": 1, "log_error": False},
        {"log_info": 1},
        {"log_verbose_level": 2**32},
        {"log_verbose_level": None},
        {"log_level": 10},
        {"log_file": "x.log"},
        {"log_format": "ISO8601"},
        {"log_levels": "debug"},
    ],
)
def test_a_setting_no_threshold_or_type_allows_is_refused_and_changes_nothing(logs, changes):
    with pytest.raises(BadInput):
        logs.update(changes)
    assert logging.getLogger(NAME).level == logging.INFO
