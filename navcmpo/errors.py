"""Errors a user can fix. The CLI prints them as one line and exits with code 2."""


class NavcmpoError(Exception):
    """A problem with the user's input (path, config, artifact), not a bug."""


class ArtifactError(NavcmpoError):
    """An artifact is missing, of the wrong kind or version, partial or corrupt."""


class ConfigError(NavcmpoError):
    """A configuration file or override is invalid."""
