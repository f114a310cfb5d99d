"""The optimizer's compiled parts (numba), loaded or compiled in one call.

Each is compiled on first use into numba's on-disk cache next to its module, so only the first process on a
machine pays the compilation (seconds each); later processes load it (well under a second). The Dockerfile
and the test session call :func:`warm_up` so that no ask pays either.
"""

from __future__ import annotations

__all__ = ["warm_up"]


def warm_up() -> None:
    """Compile (or load from the cache) the rollout kernel, DIRECT's steps and the acquisition."""
    from mboa.service.optimizer import acquisition_kernel, direct_kernel, rollout_kernel

    rollout_kernel.warm_up()
    direct_kernel.warm_up()
    acquisition_kernel.warm_up()
