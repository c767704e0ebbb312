"""Where nodes run: in this process, in local worker processes, or as tasks on a Ray cluster.

Every executor turns ``submit(spec)`` into a :class:`concurrent.futures.Future` of the node's record,
so the runner schedules the DAG the same way whatever runs it. Executors are looked up by name in
:data:`EXECUTORS`.

With Ray on a cluster, ``--out`` must be a directory every node of the cluster sees (a shared file
system, at the same path), and trajbackdoor must be installed on every node: nodes read their
dependencies' outputs from the cache and write their own there (a poisoned dataset refers to its
clean base by absolute path, so the cache cannot be moved once written). Each task
asks Ray for ``cpus_per_task`` CPUs and pins torch to as many threads.

Nodes that train (:func:`~trajbackdoor.experiments.tasks.runs_isolated`: trainings, defenses that train) run in
a fresh Python process each, started by the worker (see :func:`trajbackdoor.experiments.tasks.execute`),
so that a resumed grid reproduces an uninterrupted one. The ``inprocess`` executor runs everything in
the calling process (for debugging); its results may depend on the order of the nodes.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.core.processes import die_with_parent
from trajbackdoor.experiments.tasks import NodeSpec, execute, execute_node


class Executor(Protocol):
    name: str

    def submit(self, spec: NodeSpec, cache: str) -> Future[dict[str, Any]]: ...

    @property
    def slots(self) -> int:
        """How many nodes it runs at once (the runner keeps that many submitted)."""
        ...

    def close(self) -> None: ...


class InProcessExecutor:
    """Runs each node in the calling process, one at a time (``--executor inprocess``; easiest to debug)."""

    name = "inprocess"

    def __init__(self, threads: int | None = None):
        self.threads = threads or max(1, os.cpu_count() or 1)

    @property
    def slots(self) -> int:
        return 1

    def submit(self, spec: NodeSpec, cache: str) -> Future[dict[str, Any]]:
        future: Future[dict[str, Any]] = Future()
        try:
            future.set_result(execute_node(spec, cache, self.threads))
        except Exception as exc:
            future.set_exception(exc)
        return future

    def close(self) -> None:
        pass


class LocalExecutor:
    """A pool of ``jobs`` spawned worker processes (no forked torch state)."""

    name = "local"

    def __init__(self, jobs: int, threads: int | None = None):
        if jobs < 1:
            raise ConfigError(f"--jobs must be at least 1, got {jobs}")
        self.jobs = jobs
        self.threads = threads or max(1, (os.cpu_count() or 1) // jobs)
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        # a worker ends with this process, even one killed with SIGKILL (core/processes.py)
        return ProcessPoolExecutor(
            max_workers=self.jobs,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=die_with_parent,
            initargs=(os.getpid(),),
        )

    @property
    def slots(self) -> int:
        return self.jobs

    def submit(self, spec: NodeSpec, cache: str) -> Future[dict[str, Any]]:
        try:
            return self._pool.submit(execute, spec, cache, self.threads)
        except BrokenProcessPool:
            # a worker died (killed, out of memory): its nodes failed; the others go on in a new pool
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            return self._pool.submit(execute, spec, cache, self.threads)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class RayExecutor:
    """Nodes as Ray tasks: on the cluster at ``address``, or on a local Ray instance started here."""

    name = "ray"

    def __init__(
        self, address: str | None = None, num_cpus: int | None = None, cpus_per_task: int = 1, gpus_per_train: float = 0
    ):
        try:
            import ray
        except ImportError as exc:
            raise ConfigError("--executor ray needs the 'ray' package (pip install ray==2.60.0)") from exc
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
            self._started = True
        self.cpus_per_task = cpus_per_task
        self._remote = ray.remote(num_cpus=cpus_per_task, max_retries=0)(execute)
        # training nodes may ask for a GPU (the paper scale); the others run on CPUs
        self._remote_train = ray.remote(num_cpus=cpus_per_task, num_gpus=gpus_per_train, max_retries=0)(execute)
        total = int(ray.cluster_resources().get("CPU", 1))
        self._slots = max(1, total // cpus_per_task)

    @property
    def slots(self) -> int:
        return self._slots

    def submit(self, spec: NodeSpec, cache: str) -> Future[dict[str, Any]]:
        remote = self._remote_train if spec.kind == "train" else self._remote
        future: Future[dict[str, Any]] = remote.remote(spec, cache, self.cpus_per_task).future()
        return future

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()


ExecutorFactory = Callable[..., Executor]


def _local(jobs: int = 1, threads: int | None = None, **_: Any) -> Executor:
    return LocalExecutor(jobs, threads)


def _inprocess(threads: int | None = None, **_: Any) -> Executor:
    return InProcessExecutor(threads)


def _ray(
    address: str | None = None, jobs: int | None = None, threads: int | None = None, gpus: float = 0, **_: Any
) -> Executor:
    return RayExecutor(
        address=address, num_cpus=jobs if not address else None, cpus_per_task=threads or 1, gpus_per_train=gpus
    )


#: name -> factory(jobs=..., threads=..., address=..., gpus=...) -> Executor
EXECUTORS: dict[str, ExecutorFactory] = {"local": _local, "ray": _ray, "inprocess": _inprocess}


def make_executor(name: str, **options: Any) -> Executor:
    if name not in EXECUTORS:
        raise ConfigError(f"--executor: unknown executor {name!r}; use one of {sorted(EXECUTORS)}")
    return EXECUTORS[name](**options)
