"""How many CPU threads torch should use: the cores this process may actually run on.

``os.cpu_count()`` reports the machine's cores, not the ones a container,
``taskset`` or a cgroup quota leaves to us; oversubscribing two cores with
sixteen threads makes training several times slower. The order of precedence:

1. an explicit ``n`` (e.g. ``--threads``),
2. the environment variable ``NBTF_NUM_THREADS``,
3. ``len(os.sched_getaffinity(0))``, capped by a cgroup v2 CPU quota
   (``/sys/fs/cgroup/cpu.max``) when one is set.

torch is imported inside ``configure_torch_threads`` only, so this module can
be imported (and ``available_cores`` used) without torch.
"""

from __future__ import annotations

import math
import os

ENV_VAR = "NBTF_NUM_THREADS"


def _cgroup_quota_cores(path: str = "/sys/fs/cgroup/cpu.max") -> int | None:
    """Cores allowed by a cgroup v2 quota (``"max 100000"`` means none), or None."""
    try:
        with open(path, encoding="ascii") as fh:
            quota, period = fh.read().split()[:2]
    except (OSError, ValueError):
        return None
    if quota == "max":
        return None
    try:
        return max(1, math.ceil(int(quota) / int(period)))
    except (ValueError, ZeroDivisionError):
        return None


def available_cores() -> int:
    """CPU cores this process may run on (affinity mask, capped by a cgroup quota); at least 1."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # macOS and Windows have no sched_getaffinity
        n = os.cpu_count() or 1
    quota = _cgroup_quota_cores()
    if quota is not None:
        n = min(n, quota)
    return max(1, n)


def thread_count(n: int | None = None) -> int:
    """The number of threads to use: ``n``, else ``$NBTF_NUM_THREADS``, else ``available_cores()``."""
    if n is not None and n > 0:
        return int(n)
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        try:
            value = int(env)
        except ValueError:
            value = 0
        if value > 0:
            return value
    return available_cores()


def configure_torch_threads(n: int | None = None) -> int:
    """Set torch's intra-op thread count (see ``thread_count``) and return it."""
    import torch

    count = thread_count(n)
    if torch.get_num_threads() != count:
        torch.set_num_threads(count)
    return count
