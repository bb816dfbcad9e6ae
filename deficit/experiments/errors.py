"""Errors of experiments: a sweep that cannot run, a name that names nothing."""
from __future__ import annotations


class SweepError(RuntimeError):
    """A sweep that cannot run: bad names, a foreign results directory, a broken worker."""


class UnknownNameError(SweepError, KeyError):
    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""
