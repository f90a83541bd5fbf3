"""Benchmark cases on a Ray cluster: ``fitngp bench paper|realistic --ray ADDRESS``.

Each case that is not stored yet runs as one Ray task asking for its CPU share (``cpus``, and
as many torch threads); Ray runs as many at once as the cluster has CPUs. A case that reuses
another's field is submitted once that one is stored. Every result is stored in ``OUT/cases/``
by this process as soon as its task returns, so a stopped run resumes from what is stored, as
with ``--jobs``; the tables are written from the same store by the same code.

``ADDRESS``: ``local`` starts a Ray instance on this machine for the run (and stops it after);
``auto`` joins the one already running here (``ray start --head``); ``HOST:PORT`` a cluster's
head. Every node must import the same fitngp (installed from the same commit) and see the
benchmark's ``OUT`` at the same path (a shared file system): the cases read their scans from
``OUT/work/`` and write their run folders there. Ray is the optional ``cluster`` extra
(``pip install -e ".[cluster]"``), imported only here and only when ``--ray`` is given.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

LOCAL_OBJECT_STORE = 256 * 2**20
"""``--ray local``'s object store: the tasks pass only small result dicts (Ray's default takes
30% of the memory)."""


def case_task(fn: Callable[[], dict], threads: int) -> dict:
    """One case in a Ray worker: ``threads`` torch threads, then the case, timed."""
    from fitngp.bench.paper import _timed, _worker_init

    _worker_init(threads)
    return _timed(fn)


def connect(address: str) -> Any:
    """``ray.init`` for ``address`` (see the module doc); returns the ``ray`` module."""
    from fitngp.errors import InputError

    try:
        import ray
    except ImportError:
        raise InputError("--ray needs Ray: pip install -e \".[cluster]\" (or pip install ray)") from None
    if address == "local":
        ray.init(object_store_memory=LOCAL_OBJECT_STORE, include_dashboard=False, log_to_driver=True,
                 configure_logging=False)
    else:
        ray.init(address=address, include_dashboard=False, log_to_driver=True, configure_logging=False)
    return ray


def run_on_ray(pending: list, store: Any, address: str, cpus: int, log: Callable[[str], None] = print
               ) -> dict[str, dict]:
    """Run ``pending`` ((case, fn) pairs; a case has ``key`` and ``after``) as Ray tasks of ``cpus``
    CPUs each; each result is stored as it returns. Ctrl-C or SIGTERM cancels the tasks still
    running (the next invocation runs them again)."""
    import signal

    ray = connect(address)
    task = ray.remote(case_task).options(num_cpus=cpus, max_retries=0)
    waiting = list(pending)
    keys = {c.key for c, _ in pending}
    finished: dict[str, dict] = {}
    running: dict[Any, Any] = {}   # object ref -> case

    def stop(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, stop)
    try:
        cluster = ray.cluster_resources().get("CPU", 0)
        log(f"Ray at {address}: {cluster:g} CPUs, {cpus} per case")
        while waiting or running:
            for item in list(waiting):
                c, fn = item
                if c.after is not None and c.after in keys and c.after not in finished:
                    continue   # its field is not trained yet
                waiting.remove(item)
                log(f"  {c.key}: submitted")
                running[task.remote(fn, cpus)] = c
            if not running:
                raise RuntimeError(f"cases wait on cases that cannot run: {[c.key for c, _ in waiting]}")
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                c = running.pop(ref)
                result = store.put(c.key, ray.get(ref))
                finished[c.key] = result
                log(f"  {c.key}: done in {result['wall_s']:.0f} s ({len(finished)}/{len(pending)})")
    except BaseException:
        for ref in running:
            ray.cancel(ref, force=True)
        raise
    finally:
        signal.signal(signal.SIGTERM, old)
        ray.shutdown()
    return finished
