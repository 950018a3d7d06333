"""quadmpc: what the sitl, the autopilot and the ground station share, and the `quadmpc` command."""

import os

__version__ = "0.1.0"

BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""The variables that size BLAS's thread pool; read once, when numpy is first imported."""

# One BLAS thread per process, unless the user asked for more. The matrices here are small (the
# linear MPCs' 14 x 14, the NMPC's condensed Hessian 160 x 160): a pool of threads buys nothing on
# them, and on a loaded machine a call that wakes the pool waits for a descheduled thread while
# holding the GIL. Measured on 2 busy cores: a 5 x 5
# `expm` 0.08 ms alone, 15-20 ms with the pool; a controller rebuilt after a PARAM_SET blocked
# the control loop beside it for 0.3 s (past 1 s under load: the simulator link was declared
# lost); with one thread the rebuild takes 0.07 s. Every process imports this package before
# numpy (the sitl, autopilot and ground-station packages import it first), and children inherit it.
for _name in BLAS_THREADS:
    os.environ.setdefault(_name, "1")
