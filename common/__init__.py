"""MOPED core: the seven steps as pure functions, plus the things every process shares.

Configuration, camera, model database, message schemas and topic names live here once;
the in-process pipeline (`common.pipeline`) and the zenoh stages (`stages/`) call the same functions.
"""
