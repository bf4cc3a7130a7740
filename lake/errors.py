"""Errors of the storage layer."""


class LakeError(Exception):
    """Bad input at the lake boundary: not a lake, a bad key, a corrupt or malformed file."""


class MissingArtifactError(LakeError):
    """An artifact that a stage needs is not in the lake."""
