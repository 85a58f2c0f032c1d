"""Where a refinement's work runs: in this process, or on a dask.distributed cluster.

Both backends meet one small interface, :class:`Backend`, used by
:func:`cryoalign.refinement.iteration.iterate`:

- ``share(obj)``: an object every task needs (the data model, one half's
  :class:`~cryoalign.refinement.estep.SearchSetup` with its reference) — sent once to every
  worker (``client.scatter(broadcast=True)``), passed as it is in process;
- ``map(fn, items, *shared)``: ``fn(item, *shared)`` for every item (E-step chunks:
  indices and the chunk's previous poses; M-step groups of particles), returning a handle;
  ``results(handles, progress)``: the results in item order;
- ``sum_accumulators(handles)``: the M-step reduction, a pairwise sum in a fixed tree
  (``((a0 + a1) + (a2 + a3)) + ...``), on the cluster.

What makes the result independent of the number of workers: tasks carry indices, never
random state (the E-step's random lattice turns are drawn once per pass and half in
:func:`~cryoalign.refinement.estep.prepare_search` and shared); the E-step chunks are the
``chunk_size`` chunks of the in-process loop; the M-step groups (``mstep_group``
particles) and the reduction tree depend only on the data. So a run on 1 worker and on N
workers does the same float operations in the same order (identical poses and maps).
In process, the M-step inserts a whole half into one accumulator (as before this module
existed); its maps differ from the grouped sums of a cluster only by float rounding
(docs/distributed.md gives the measured size).
"""

from __future__ import annotations

from typing import Any, Callable, Protocol, Sequence

import numpy as np

from cryoalign.errors import InputError
from cryoalign.reconstruct.backproject import Accumulator

#: Environment of LocalCluster workers: one thread each for BLAS, OpenMP and numba
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1"}


class Backend(Protocol):
    """Where the tasks of an iteration run (see the module docstring); a new backend
    (e.g. a GPU queue or another scheduler) meets this interface."""

    @property
    def workers(self) -> int: ...

    def describe(self) -> str: ...

    def mstep_group_size(self, chunk_size: int) -> int | None: ...

    def share(self, obj: Any) -> Any: ...

    def forget(self, obj: Any) -> None: ...

    def map(self, fn: Callable, items: Sequence, *shared: Any, progress: Callable[[int], None] | None = None,
            sizes: Sequence[int] | None = None) -> list: ...

    def results(self, handles: list, progress: Callable[[int], None] | None = None,
                sizes: Sequence[int] | None = None) -> list: ...

    def sum_accumulators(self, handles: list) -> Accumulator: ...

    def close(self) -> None: ...


def add_accumulators(a: Accumulator, b: Accumulator) -> Accumulator:
    """The sum of two accumulators of the same box (a new one)."""
    return Accumulator(a.data + b.data, a.weight + b.weight, a.box_size, a.pad, a.threads)


def tree_sum(items: Sequence, add: Callable[[Any, Any], Any]):
    """``items`` summed pairwise, level by level (the order depends on ``len(items)`` only)."""
    items = list(items)
    if not items:
        raise ValueError("nothing to sum")
    while len(items) > 1:
        nxt = [add(a, b) for a, b in zip(items[0::2], items[1::2])]
        if len(items) % 2:
            nxt.append(items[-1])
        items = nxt
    return items[0]


def groups(indices: np.ndarray, size: int | None) -> list[slice]:
    """Slices of ``indices`` into groups of ``size`` (``None``: one group)."""
    n = len(indices)
    if size is None or n == 0:
        return [slice(0, n)]
    return [slice(s, s + size) for s in range(0, n, size)]


class SerialBackend:
    """Everything in this process, in order (the default; nothing is copied).

    ``mstep_group=None`` accumulates each half in one pass (the behaviour without a
    backend); a number groups the M-step as the dask backend does (``DaskBackend``'s
    ``mstep_group``), which gives the cluster's maps bit for bit."""

    workers = 1

    def __init__(self, mstep_group: int | None = None):
        self.mstep_group = mstep_group

    def describe(self) -> str:
        return "in process"

    def mstep_group_size(self, chunk_size: int) -> int | None:
        return self.mstep_group

    def share(self, obj):
        return obj

    def forget(self, obj) -> None:
        pass

    def map(self, fn: Callable, items: Sequence, *shared, progress=None, sizes=None) -> list:
        out = []
        for i, item in enumerate(items):
            out.append(fn(item, *shared))
            if progress is not None:
                progress(1 if sizes is None else sizes[i])
        return out

    def results(self, handles: list, progress=None, sizes=None) -> list:
        return handles

    def sum_accumulators(self, handles: list) -> Accumulator:
        return tree_sum(handles, add_accumulators)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DaskBackend:
    """Tasks on a dask.distributed cluster: a ``LocalCluster`` of ``workers`` single-threaded
    processes (:meth:`local`) or an existing scheduler (:meth:`connect`).

    ``mstep_group`` particles go into one M-step task's accumulator (default: 4 chunks
    of the run's ``chunk_size``, set by the loop); the partial accumulators are summed on
    the cluster in a fixed tree, and only the sum comes back."""

    def __init__(self, client, cluster=None, mstep_group: int | None = None):
        self.client, self.cluster, self.mstep_group = client, cluster, mstep_group
        self._shared: dict[int, tuple[Any, Any]] = {}

    @classmethod
    def local(cls, workers: int, mstep_group: int | None = None) -> "DaskBackend":
        """A LocalCluster of ``workers`` processes, one thread each (no dashboard)."""
        from dask.distributed import Client, LocalCluster
        if workers < 1:
            raise InputError(f"--workers {workers}: expected >= 1")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, env=dict(WORKER_ENV))
        return cls(Client(cluster), cluster, mstep_group)

    @classmethod
    def connect(cls, address: str, mstep_group: int | None = None) -> "DaskBackend":
        """A client of the running scheduler at ``address`` (``tcp://host:8786`` or a
        scheduler file path ending in ``.json``)."""
        from dask.distributed import Client
        if address.endswith(".json"):
            return cls(Client(scheduler_file=address), None, mstep_group)
        return cls(Client(address), None, mstep_group)

    @property
    def workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def describe(self) -> str:
        where = "LocalCluster" if self.cluster is not None else self.client.scheduler.address
        n = self.workers
        return f"dask ({where}, {n} worker{'' if n == 1 else 's'})"

    def mstep_group_size(self, chunk_size: int) -> int:
        """Particles per M-step task: ``mstep_group``, or 4 chunks."""
        return self.mstep_group or 4 * chunk_size

    def share(self, obj):
        """``obj`` on every worker (scattered once per object; the data model is kept for
        the whole run)."""
        key = id(obj)
        if key not in self._shared:
            self._shared[key] = (obj, self.client.scatter(obj, broadcast=True, hash=False))
        return self._shared[key][1]

    def forget(self, obj) -> None:
        """Release a shared object (one half's search setup, after its E-step)."""
        self._shared.pop(id(obj), None)

    def map(self, fn: Callable, items: Sequence, *shared, progress=None, sizes=None) -> list:
        return [self.client.submit(fn, item, *shared, pure=False) for item in items]

    def results(self, handles: list, progress=None, sizes=None) -> list:
        from dask.distributed import as_completed
        if progress is not None:
            where = {f.key: i for i, f in enumerate(handles)}
            for f in as_completed(handles):
                f.result()                                   # raise a task's error here
                progress(1 if sizes is None else sizes[where[f.key]])
        return self.client.gather(handles)

    def sum_accumulators(self, handles: list) -> Accumulator:
        total = tree_sum(handles, lambda a, b: self.client.submit(add_accumulators, a, b, pure=False))
        return total.result()

    def close(self) -> None:
        self._shared.clear()
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_backend(workers: int | None = None, scheduler: str | None = None) -> Backend | None:
    """The backend of ``--workers`` / ``--scheduler`` (neither: ``None``, in process as
    without a backend)."""
    if workers is not None and scheduler is not None:
        raise InputError("--workers and --scheduler: give one of them")
    if scheduler is not None:
        return DaskBackend.connect(scheduler)
    if workers is not None:
        return DaskBackend.local(workers)
    return None


# ---- the tasks (module-level functions: workers import them by name) ----

def estep_task(item, model, setups):
    """One E-step chunk on a worker, against every class: ``item = (indices, (ChunkStart, ...))``
    and ``setups`` one :class:`~cryoalign.refinement.estep.SearchSetup` per class, which share
    the plan (and so the scoring frequencies): the chunk's images are prepared once. Returns
    one :class:`~cryoalign.refinement.estep.ChunkResult` per class."""
    from cryoalign.refinement.estep import search_chunk
    chunk, starts = item
    prepared = model.prepare(chunk, max(s.freqs.reach for s in setups))    # CTFs to where scored
    return [search_chunk(setup, prepared, start) for setup, start in zip(setups, starts)]


def spread_task(item, model, setups):
    """The pose sigmas of one chunk against every class (:func:`estep_task`'s arguments, the
    setups the other half's): one :class:`~cryoalign.refinement.estep.ChunkResult` per
    class, from :func:`~cryoalign.refinement.estep.spread_chunk`."""
    from cryoalign.refinement.estep import spread_chunk
    chunk, starts = item
    prepared = model.prepare(chunk, max(s.freqs.reach for s in setups))
    return [spread_chunk(setup, prepared, start) for setup, start in zip(setups, starts)]


def mstep_task(item, model, config):
    """One M-step group on a worker: ``item = (indices, WeightedPoses)`` -> Accumulator."""
    indices, poses = item
    return model.accumulate(indices, poses, config)
