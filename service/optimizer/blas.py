"""One BLAS thread while the optimizer computes, whoever calls it.

The optimizer's linear algebra is many small matrices (n x n with n the number of trials, batches of a
few hundred rollout rows): there a second BLAS thread only adds synchronization, and on a 2-core machine
two BLAS threads made a cold BOA ask at 200 trials 7.4x slower (docs/results/blas_threads.md). ``mboa
serve`` and the benchmarks set the BLAS variables before numpy loads; a program that uses
:class:`~mboa.service.optimizer.Optimizer` in its own process has whatever its BLAS chose (one thread per
core by default), so each ask limits the loaded BLAS libraries to one thread for its duration
(threadpoolctl, the standard tool for this) and gives the caller's setting back after.

The limit is process-wide while it lasts: another thread of the caller that runs BLAS during an ask runs it
single-threaded too, and of two asks computed at once in threads, the first to finish restores the
caller's setting for the other's remainder (the result is the same, only its speed differs).
"""

from __future__ import annotations

import threading
from contextlib import AbstractContextManager

from threadpoolctl import ThreadpoolController

_controller: ThreadpoolController | None = None
_controller_lock = threading.Lock()


def one_blas_thread() -> AbstractContextManager:
    """A context in which the loaded BLAS libraries use one thread (about 30 us to enter and leave)."""
    global _controller
    if _controller is None:
        with _controller_lock:
            if _controller is None:  # made on first use, once numpy's and scipy's BLAS are loaded
                _controller = ThreadpoolController()
    return _controller.limit(limits=1, user_api="blas")
