"""Errors the runner reports as one line (no traceback)."""


class SpecError(Exception):
    """pipeline.yaml / scene.yaml is invalid: the message names FILE:LINE and the fix."""


class RunError(Exception):
    """A run could not proceed (lock held, stage failed, upstream missing)."""
