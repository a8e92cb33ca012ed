"""The command line (`saucer-sitl`, :mod:`scripts.cli`): one module per subcommand and their shared `common`."""

import os as _os

# One BLAS thread (set before numpy loads OpenBLAS; a user's setting wins): the BLAS calls
# are on 2x2 matrices (scipy's expm, when a parameter changes in flight), where OpenBLAS's
# worker threads only spin: the reference filter's discretisation took p99 11.6 ms of the
# process's CPU (4 ms of the calling thread's) with them, 0.6 ms without (measured on 2
# busy cores), inside the autopilot's event loop.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from sitl import numba_cache as _numba_cache  # noqa: E402, F401  (before numba is imported)
