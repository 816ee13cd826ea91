"""Ray, lazily: the optional ``[cluster]`` extra (``pip install 'torquematch[cluster]'``).

Nothing here imports Ray at module load; ``import_ray()`` does, and fails with
one clear ``ClusterError`` line when it is not installed. Used by the offline
build (``build --ray``: one Ray task per motion file, ``ray_imap``) and by the
sharded daemon (stream/ray_executor.py).

Addresses: ``"local"`` (``--ray`` without a value) or None lets ``ray.init()`` decide:
join the cluster named by ``RAY_ADDRESS`` or started on this machine with
``ray start --head``, else start a local one; ``"auto"`` requires a running
cluster; ``"HOST:PORT"`` (the head's GCS port, 6379 by default) joins that one.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .errors import ClusterError

LOCAL = "local"  # the value of a bare ``--ray``: ray.init() finds or starts a cluster
INSTALL_HINT = "pip install 'torquematch[cluster]'"


def import_ray() -> Any:
    """The ``ray`` module, or ClusterError saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise ClusterError(f"Ray is not installed ({exc}); {INSTALL_HINT}") from None
    return ray


def ray_init(address: str | None = None, num_cpus: int | None = None) -> Any:
    """Connect to (or start) a Ray cluster once per process; returns ``ray``.

    num_cpus : only for a local cluster started here (default: this machine's
        cores); ignored when joining an existing one.
    """
    ray = import_ray()
    if ray.is_initialized():
        return ray
    address = None if address in (None, "", LOCAL) else address
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
    if address:
        kwargs["address"] = address
    elif num_cpus is not None and not os.environ.get("RAY_ADDRESS"):
        kwargs["num_cpus"] = int(num_cpus)
    try:
        ray.init(**kwargs)
    except Exception as exc:  # ConnectionError, RuntimeError, ValueError by version and cause
        raise ClusterError(f"cannot start or join the Ray cluster at {address or 'local'}: {exc}") from None
    return ray


def ray_imap(
    fn: Callable[[Any], Any], items: Iterable[Any], address: str | None = None, max_in_flight: int | None = None
) -> Iterator[Any]:
    """``fn`` over ``items`` as Ray tasks, results in input order (like Pool.imap).

    At most ``max_in_flight`` tasks are submitted ahead (default 4 per cluster
    CPU), so a million-file collection does not queue a million tasks. ``fn``
    must be a module-level function (Ray ships it by reference) and its
    arguments and results small or numpy arrays.
    """
    ray = ray_init(address)
    task = ray.remote(num_cpus=1)(fn)
    limit = max_in_flight or max(2, 4 * int(ray.cluster_resources().get("CPU", 1)))
    pending: deque = deque()
    it = iter(items)
    for item in it:
        pending.append(task.remote(item))
        if len(pending) >= limit:
            break
    while pending:
        ref = pending.popleft()
        nxt = next(it, _END)
        if nxt is not _END:
            pending.append(task.remote(nxt))
        yield ray.get(ref)


_END = object()
