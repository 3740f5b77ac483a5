# Handed to pyswarms through LOG_CFG (see optim/pso.py). pyswarms 1.3.0 otherwise calls
# logging.config.dictConfig with a config that adds a console handler and a report.log file handler
# to the root logger every time it builds an optimiser. An incremental config with nothing in it is
# a no-op: no file, root logger untouched.
version: 1
incremental: true
