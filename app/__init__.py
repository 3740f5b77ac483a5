"""The hitchfit service and command line; uses :mod:`optim` and :mod:`model`."""
