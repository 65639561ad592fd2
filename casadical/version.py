"""The package version, one place for the package, the study fingerprint and the cache keys."""

__version__ = "0.1.0"
