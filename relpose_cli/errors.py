"""The one exception type the CLI turns into a clean one-line error and a non-zero exit."""


class RelposeError(Exception):
    """A problem the user can fix: bad input, missing file, corrupt checkpoint, wrong shapes."""

    exit_code = 2
