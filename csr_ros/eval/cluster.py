"""Independent tasks (csr_eval's episodes) on a dask.distributed cluster, or serially in this process.

Each worker process (or, serially, this process) hosts one lazily built runner (for csr_eval: the simulator,
detectors and encoders) in a thread of its own, because MuJoCo's GL context can only be used and freed in the
thread that made it. A task is `fn(runner, *args)`, where `runner()` returns that thread's runner.

The cluster is a LocalCluster made here (worker processes, one thread each, listening on 127.0.0.1 only, no
dashboard) or a running one at a scheduler address. dask moves tasks and results between the client, the
scheduler and the workers with pickle, so an address must only ever point at a cluster you trust: anyone who
can talk to that scheduler can run code in this process and on every worker.

A worker lost in the middle of a task (killed, out of memory, crashed) is replaced by its nanny and the
scheduler runs the task again elsewhere, up to `distributed.scheduler.allowed-failures` times (3 by default);
a task that kills every worker it runs on is then reported as failed (KilledWorker) rather than retried
forever. An exception inside a task is the task's own business: csr_eval records it as a failed episode.
"""

from __future__ import annotations

import asyncio
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from distributed.diagnostics.plugin import WorkerPlugin

if TYPE_CHECKING:
    from distributed import Client, Worker

# Worker processes start with these (besides what they inherit from this process): one BLAS/OpenMP thread
# each, as the episodes were always run, so N workers use N cores and the numbers do not depend on N.
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
CONNECT_TIMEOUT_S = 120  # generous: workers import torch and MuJoCo, slow on a loaded 2-core machine


class RunnerHost(WorkerPlugin):
    """A runner built on first use and used, then closed, in one thread of its own (a dask worker plugin).

    On a worker, dask calls setup() when the plugin is registered and on every worker that joins later (a
    replaced one included) and teardown() when it is unregistered or the worker closes; in this process
    `serial` calls them.
    """

    def __init__(self, make_runner: Callable[[], Any]) -> None:
        self.make_runner = make_runner
        self._thread: ThreadPoolExecutor | None = None
        self._runner: Any = None

    def setup(self, worker: Worker | None = None) -> None:
        self._thread = ThreadPoolExecutor(1, thread_name_prefix="csr-runner")

    def teardown(self, worker: Worker | None = None) -> None:
        if self._thread is None:
            return
        self._thread.submit(self._close)  # after a task still running there, in the runner's own thread
        # In this process wait for it; a worker's event loop must not block on a running task.
        self._thread.shutdown(wait=worker is None)
        self._thread = None

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """fn(runner, *args) in the runner's thread; `runner()` builds the runner the first time."""
        if self._thread is None:
            raise RuntimeError("RunnerHost.call before setup() or after teardown()")
        return self._thread.submit(fn, self._get_runner, *args).result()

    def _get_runner(self) -> Any:
        if self._runner is None:
            self._runner = self.make_runner()
        return self._runner

    def _close(self) -> None:
        runner, self._runner = self._runner, None
        if runner is not None and hasattr(runner, "close"):
            runner.close()


def _call_on_worker(plugin: str, fn: Callable[..., Any], *args: Any) -> Any:
    """The task that runs on a worker: fn on the runner that this worker's plugin `plugin` hosts."""
    from distributed import get_worker

    return get_worker().plugins[plugin].call(fn, *args)


def serial(
    make_runner: Callable[[], Any], fn: Callable[..., Any], calls: Sequence[tuple[Any, ...]]
) -> Iterator[tuple[int, Any]]:
    """(index, fn(runner, *calls[index])) one after the other in this process, on one runner."""
    host = RunnerHost(make_runner)
    host.setup()
    try:
        for k, args in enumerate(calls):
            yield k, host.call(fn, *args)
    finally:
        host.teardown()


def on_cluster(
    client: Client,
    make_runner: Callable[[], Any],
    fn: Callable[..., Any],
    calls: Sequence[tuple[Any, ...]],
    name: str = "csr-runner",
) -> Iterator[tuple[int, Any]]:
    """(index, result) as each task finishes on the cluster, each task fn(runner, *calls[index]) on a runner
    that every worker builds once. A task the engine could not finish (its worker was lost too often, the
    scheduler went away) gives its exception as the result instead of raising, so the others go on."""
    from distributed import as_completed

    plugin = f"{name}-{uuid.uuid4().hex[:12]}"  # a runner per call: another call may configure another
    client.register_plugin(RunnerHost(make_runner), name=plugin)
    futures = {}
    try:
        for k, args in enumerate(calls):
            # pure=False: never deduplicated or cached. No retries: a task's exception is its result.
            future = client.submit(_call_on_worker, plugin, fn, *args, key=f"{plugin}-{k}", pure=False)
            futures[future] = k
        for future in as_completed(futures):
            try:
                result = future.result()
            except (Exception, asyncio.CancelledError) as err:  # KilledWorker, a lost scheduler, ...
                result = err
            yield futures[future], result
            future.release()
    finally:
        client.cancel(list(futures))  # tasks not collected (an error in the caller, Ctrl-C) stop here
        client.unregister_worker_plugin(plugin)


@contextmanager
def connect(scheduler: str | None, workers: int) -> Iterator[Client]:
    """A client of the running cluster at `scheduler` (tcp://host:port), or of a LocalCluster of `workers`
    processes made here and closed on exit."""
    import dask
    from distributed import Client, LocalCluster

    with dask.config.set({"distributed.comm.timeouts.connect": f"{CONNECT_TIMEOUT_S}s"}):
        if scheduler:
            with Client(scheduler, timeout=CONNECT_TIMEOUT_S) as client:
                client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
                yield client
            return
        with (
            LocalCluster(
                n_workers=workers,
                threads_per_worker=1,  # one episode at a time per process
                processes=True,
                host="127.0.0.1",  # scheduler, nannies and workers listen on loopback only
                dashboard_address=None,
                worker_dashboard_address=None,
                # The scheduler's HTTP routes (health, metrics) still listen: a free port, not 8787, so that
                # two runs side by side do not meet.
                scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                env=WORKER_ENV,
            ) as cluster,
            Client(cluster) as client,
        ):
            yield client
