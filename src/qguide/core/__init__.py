"""The machinery every stage shares: atomic I/O, the artifact store, the settings mechanism and the run
configuration, checkpoints, seeding, errors and distributed execution.
"""
