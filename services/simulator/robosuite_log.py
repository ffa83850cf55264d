"""Keep robosuite's console chatter out of our commands unless `--verbose`.

robosuite logs through one logger, `robosuite_logs` (its `ROBOSUITE_DEFAULT_LOGGER`, made in
robosuite/utils/log_utils.py when robosuite is first imported, at the INFO level of
robosuite.macros.CONSOLE_LOGGING_LEVEL). Importing robosuite and building one Panda environment
prints about a dozen lines: no private macro file, robosuite_models and mink missing, the
controller file it loads, and one "the config has defined for the controller 'left'..."
warning per body part the Panda lacks. None of them is ours to act on.

`quiet_robosuite()` adds a filter to that logger that drops records below ERROR unless the
environment variable PHOENIX_VERBOSE is set to a non-empty value other than "0" (the root
`phoenix --verbose` sets it, and demo-collection workers inherit it). A logger's filter survives
robosuite's own `setLevel` when its logger is created, so calling this before robosuite is
imported silences the import-time lines too; calling it again is a no-op. The filter reads the
variable at every record, so setting it later takes effect at once.
"""

from __future__ import annotations

import logging
import os

LOGGER_NAME = "robosuite_logs"  # robosuite.utils.log_utils.DefaultLogger's default
VERBOSE_ENV = "PHOENIX_VERBOSE"


def verbose() -> bool:
    return os.environ.get(VERBOSE_ENV, "") not in ("", "0")


class _BelowErrorUnlessVerbose(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR or verbose()


_FILTER = _BelowErrorUnlessVerbose()


def quiet_robosuite() -> None:
    """Install the filter on robosuite's logger (idempotent; safe before robosuite is imported)."""
    logger = logging.getLogger(LOGGER_NAME)
    if _FILTER not in logger.filters:
        logger.addFilter(_FILTER)
