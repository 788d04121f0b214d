"""Errors a user can act on: the CLI prints them as one line and exits non-zero."""


class CvflError(Exception):
    """Base class for every error caused by user input (config, data, arguments)."""


class ConfigError(CvflError):
    """A configuration value is unknown, malformed or out of range."""


class DataError(CvflError):
    """A dataset is missing, corrupt or does not match its checksum."""


class QuorumLost(CvflError):
    """Fewer vehicles remain connected than ``network.quorum`` asks: the run cannot go on as configured."""
