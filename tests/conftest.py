import sys
from pathlib import Path

import common  # noqa: F401  (first: it sets the BLAS thread count before numpy loads)

sys.path.insert(0, str(Path(__file__).resolve().parent))
