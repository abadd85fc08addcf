"""Package logger: library code logs, the CLI decides what reaches the terminal."""

import logging

logger = logging.getLogger("relpose")
