"""Errors of the pipeline layer."""


class PipelineError(Exception):
    """Bad usage or bad input: a malformed pipeline file, an unknown stage or option."""
