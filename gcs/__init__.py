"""gcs: a ground control station for small indoor drones flown by one camera."""

__version__ = "0.1.0"

import os as _os

# The station runs its own threads on a 2-core budget (the simulated drone has one core of it);
# OpenBLAS's thread pool fighting them for the cores made the EKF's small matrix products 3–10×
# slower. A value the user sets wins.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
