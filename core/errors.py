"""vislam's user-facing errors: one root, each message one line naming the problem.

The command line catches `VislamError` once: one line on stderr, exit code 2 (`UsageError` goes
through argparse's own ``parser.error``, which also prints the usage).
"""


class VislamError(Exception):
    """Root of every error a user can cause: bad data, a bad config, flags that do not fit."""


class DatasetError(VislamError, ValueError):
    """A problem with an input file or dataset name."""


class ConfigError(VislamError, ValueError):
    """A problem with a config file or value."""


class UsageError(VislamError):
    """Flags of a command that do not fit together."""


class ClusterError(VislamError):
    """Parallel work that cannot start: Dask not installed, a scheduler that cannot be reached."""
