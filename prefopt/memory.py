r"""Memory checks of batched workloads, before anything is allocated.

A request such as a billion runs or a million joint samples gets a clear
:class:`~prefopt.exceptions.InputDataError` with the estimate and what fits,
instead of dying in the allocator. Re-exported by :mod:`prefopt.validation`.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable

from prefopt.exceptions import InputDataError

__all__ = [
    "available_memory",
    "check_batch_memory",
    "check_sample_memory",
    "loop_bytes_per_run",
]


def check_sample_memory(num_samples: int, values_per_sample: int) -> None:
    r"""Refuse joint posterior samples that cannot fit in the memory available now.

    Drawing ``n`` samples of ``V`` values holds about three float64 tensors of
    ``n x V`` at once (the standard normal draws, the samples and their
    comparison with the best); the estimate is checked before anything is
    allocated.

    Args:
        num_samples: ``n``, the number of samples.
        values_per_sample: ``V``, the values of one sample (``batch x N``).

    Raises:
        InputDataError: If ``3 * 8 * n * V`` bytes exceed the available memory;
            the message gives the estimate and the largest ``n`` that fits.
    """
    per_sample = 24 * max(int(values_per_sample), 1)
    need = int(num_samples) * per_sample
    have = _memory_for(need)
    if need > have:
        raise InputDataError(
            f"{num_samples} joint samples of {values_per_sample} values need about "
            f"{need / 2**30:.1f} GiB, but {have / 2**30:.1f} GiB are available; use at "
            f"most {have // per_sample} samples (num_samples) or fewer candidates"
        )


def available_memory() -> int:
    """Bytes of memory available to a new allocation (``MemAvailable``; else physical)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 2**40  # unknown: do not refuse


# the last reading of the available memory: (time.monotonic(), bytes, the function read)
_last_reading: tuple[float, int, Callable[[], int] | None] = (-math.inf, 0, None)
_READING_LIFETIME_S = 1.0


def _memory_for(need: int) -> int:
    """The available memory, to compare with a request of ``need`` bytes.

    A reading less than a second old is reused while the request needs at most
    an eighth of what is left of it, so that a loop checking small requests
    every iteration does not read ``/proc/meminfo`` each time. Each reuse takes
    the request off the cached reading, as if it were still held, so a run of
    reused grants never adds up to more than the reading; a larger request
    always gets a fresh reading (as does a replaced :func:`available_memory`).
    """
    global _last_reading
    read = available_memory  # (looked up now: tests replace it)
    stamp, have, source = _last_reading
    now = time.monotonic()
    if source is read and 8 * need <= have and now - stamp < _READING_LIFETIME_S:
        _last_reading = (stamp, have - need, source)
        return have
    have = read()
    _last_reading = (now, have, read)
    return have


def loop_bytes_per_run(num_comparisons: int, num_candidates: int) -> int:
    r"""A run's working memory in a batched preference loop, in bytes (an estimate).

    The Laplace state holds about six `m x m` float64 matrices (the Gram matrix,
    its factor, the dual covariance and temporaries), the cross-covariance rows
    and samples on the candidates about three `m x N` and four `N`-vectors.
    """
    m, N = max(int(num_comparisons), 1), max(int(num_candidates), 1)
    return 8 * (6 * m * m + 3 * m * N + 4 * N)


def check_batch_memory(runs: int, bytes_per_run: int, what: str) -> None:
    """Refuse a batched workload that cannot fit in the memory available now.

    The estimate is checked before anything is allocated, so that a request such
    as a billion runs gets a clear message instead of dying in the allocator.

    Raises:
        InputDataError: If ``runs * bytes_per_run`` exceeds the available memory;
            the message gives the estimate and the number of runs that fit.
    """
    need = runs * bytes_per_run
    have = _memory_for(need)
    if need > have:
        fit = max(have // max(bytes_per_run, 1), 0)
        raise InputDataError(
            f"{what}: {runs} runs need about {need / 2**30:.1f} GiB, but "
            f"{have / 2**30:.1f} GiB are available; use at most {fit} runs per call "
            "(or run the study in several chunks with different seeds)"
        )
