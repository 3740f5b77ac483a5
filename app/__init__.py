"""The hitchfit service and command line; uses :mod:`optim` and :mod:`model`."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("hitchfit")
except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
    __version__ = "0.0.0"
