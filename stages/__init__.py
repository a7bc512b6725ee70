import common  # noqa: F401  (first: it limits OpenBLAS to one thread before numpy loads)
