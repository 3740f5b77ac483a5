"""Physics and data of hitchfit: runs, TruckSim file formats, vehicle and hitch models, simulators.

This package imports neither :mod:`optim` nor :mod:`app`.
"""
