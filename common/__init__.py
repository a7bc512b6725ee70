"""MOPED core: the seven steps as pure functions, plus the things every process shares.

Configuration, camera, model database, message schemas and topic names live here once;
the in-process pipeline (`common.detect.pipeline`) and the zenoh stages (`stages/`) call the same functions.
"""
import os

# The steps' matrix products are small; OpenBLAS's extra threads would only spin after each one and take
# the cores SIFT and FLANN are using (measured: SIFT 172 -> 231 ms right after a BLAS call, 2 cores).
# Set before numpy is first imported; an explicit OPENBLAS_NUM_THREADS wins. (threadpoolctl limits a library
# once it is loaded, when OpenBLAS has started its threads: detection measures the same, but each process
# starts about 130 ms later on 2 cores.)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
