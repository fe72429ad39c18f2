"""Per-view work on a Ray cluster: long-lived worker actors, results back in item order.

Each worker is an actor that calls ``job.setup()`` once (loads the network, opens the workspace)
and then runs ``job.work`` for one item per task. The driver keeps every ready worker busy with
at most :data:`TASKS_PER_WORKER` items queued (so the next item is waiting when one ends), holds
finished results until the items before them are done, and yields them in item order. A worker that dies is started again by Ray, up to ``max_restarts`` times, and its unfinished
items are sent to it again; an item whose worker died more often fails with :class:`ClusterError`.

Where the outputs are files (depth maps), the workers write them to the shared workspace
themselves; only small results (a view id, a view's fused points) travel back to the driver.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import sys
import time
from collections import deque
from collections.abc import Iterable, Iterator
from types import ModuleType
from typing import TypeVar

from etmvs_cli.errors import ClusterError, InputError
from etmvs_cli.run.job import ClusterOptions, ViewJob

Item = TypeVar("Item")
Result = TypeVar("Result")

INSTALL_HINT = 'Ray is not installed; install it with: pip install "etmvs[cluster]"'
#: Items queued on one worker at a time: one running, one waiting with its inputs sent.
TASKS_PER_WORKER = 2
#: Finished results held for the items before them, per worker, before dispatch pauses.
RESULTS_AHEAD_PER_WORKER = 2
#: Seconds to wait for a TCP connection to the head before reporting it unreachable.
CONNECT_TIMEOUT_S = 5.0
LOCAL_HOST = "127.0.0.1"
#: Read by Ray as it is imported: "0" makes it treat this machine as a cluster of one on 127.0.0.1.
SINGLE_MACHINE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def import_ray(local: bool = False) -> ModuleType:
    """The ``ray`` module, or :class:`ClusterError` saying how to install it.

    ``local``: the run will start its own Ray instance. Ray then gives its servers the machine's
    network address (listening on every interface) unless, when it is first imported, the
    environment says it is on one machine only; this process and the servers it starts then use
    127.0.0.1. Joining a cluster needs the real address, so only a local run asks for this.
    """
    if local and "ray" not in sys.modules:
        os.environ.setdefault(SINGLE_MACHINE_ENV, "0")
    try:
        import ray
    except ImportError:
        raise ClusterError(INSTALL_HINT) from None
    return ray


class ViewWorker:
    """A long-lived worker: the job's state, built once, and one item per call of :meth:`run`."""

    def __init__(self, job: ViewJob, threads: int | None):
        from etmvs_cli.heap import reuse_freed_memory

        reuse_freed_memory()  # a worker is one long job, as the command-line process is (see heap.py)
        if threads is not None:
            import torch

            torch.set_num_threads(threads)
        self._job = job
        self._state = None
        self._has_state = False

    def _ensure_state(self):
        if not self._has_state:
            self._state = self._job.setup()
            self._has_state = True
        return self._state

    def start(self) -> int:
        """Build the state now (so that set-up errors surface before any item); the process id."""
        self._ensure_state()
        return os.getpid()

    def run(self, item):
        return self._job.work(self._ensure_state(), item)


def run_on_ray(job: ViewJob, items: Iterable[Item], options: ClusterOptions) -> Iterator[Result]:
    """``job`` over ``items`` on Ray workers; results in the order of ``items``.

    Connects to ``options.address`` (or starts a local instance, shut down at the end; nothing is
    started when there are no items). An exception raised by ``job`` is raised here, as itself,
    where its item is reached; the workers are stopped then, and when the consumer stops early.
    """
    items = list(items)
    if not items:
        return
    ray = import_ray(local=options.address is None)
    with ray_session(ray, options):
        workers, resources = _start_workers(ray, job, options, len(items))
        try:
            yield from _ordered_results(ray, job, workers, items, options, resources)
        finally:
            for worker in workers:
                ray.kill(worker)


@contextlib.contextmanager
def ray_session(ray: ModuleType, options: ClusterOptions) -> Iterator[None]:
    """Within the block this process is connected to Ray (see :class:`ClusterOptions`).

    A connection this process already has is used as it is and left open.
    """
    if ray.is_initialized():
        yield
        return
    quiet = {"logging_level": logging.WARNING, "log_to_driver": False, "configure_logging": True}
    if options.address is not None:
        try:
            ray.init(address=options.address, **quiet)
        except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ValueError ...
            raise ClusterError(f"cannot join the Ray cluster at {options.address}: {_join_failure(exc)}") from None
    else:
        ray.init(include_dashboard=False, _node_ip_address=LOCAL_HOST, **quiet)
    try:
        yield
    finally:
        ray.shutdown()


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """:class:`ClusterError` naming ``address`` unless something accepts connections there.

    ``"auto"`` (the cluster started on this machine) is left to Ray, which fails at once when
    there is none.
    """
    if address == "auto":
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"--ray-address must be HOST:PORT of the head node (or auto), got {address!r}")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        reason = exc.strerror or exc.__class__.__name__
        raise ClusterError(f"no Ray cluster reachable at {address} ({reason}); start one with "
                           f"`ray start --head` or check --ray-address") from None


def _start_workers(ray: ModuleType, job: ViewJob, options: ClusterOptions, num_items: int):
    """Create the worker actors; returns them and the resources each one asks for."""
    available = ray.cluster_resources()
    gpus = int(available.get("GPU", 0)) if job.device != "cpu" else 0
    if gpus:
        resources, threads, fits = {"num_cpus": 1, "num_gpus": 1}, None, gpus
    else:
        resources, threads = {"num_cpus": options.cpus_per_actor}, options.cpus_per_actor
        fits = max(1, int(available.get("CPU", 0)) // options.cpus_per_actor)
    count = min(options.actors or fits, num_items)
    actor_class = ray.remote(ViewWorker).options(
        max_restarts=options.max_restarts, max_task_retries=options.max_restarts, **resources)
    return [actor_class.remote(job, threads) for _ in range(count)], resources


def _ordered_results(ray: ModuleType, job: ViewJob, workers: list, items: list, options: ClusterOptions,
                     resources: dict) -> Iterator:
    starting = {worker.start.remote(): worker for worker in workers}
    free_slots: deque = deque()  # one entry per task a ready worker can take now
    pending: dict = {}  # task reference -> (item index, the worker running it)
    finished: dict[int, object] = {}
    next_to_send, next_to_yield = 0, 0
    results_ahead = RESULTS_AHEAD_PER_WORKER * len(workers)
    deadline = time.monotonic() + options.start_timeout_s
    any_ready = False
    while next_to_yield < len(items):
        while free_slots and next_to_send < len(items) and len(finished) < results_ahead:
            worker = free_slots.popleft()
            pending[worker.run.remote(items[next_to_send])] = (next_to_send, worker)
            next_to_send += 1
        timeout = None if any_ready else max(deadline - time.monotonic(), 0.0)
        done, _ = ray.wait([*pending, *starting], num_returns=1, timeout=timeout)
        if not done:
            raise ClusterError(
                f"no Ray worker started within {options.start_timeout_s:g} s: each asks for "
                f"{_describe(resources)}, the cluster has {_describe(ray.cluster_resources())}")
        ref = done[0]
        if ref in starting:
            worker = starting.pop(ref)
            _result(ray, ref, "starting a worker")
            any_ready = True
            free_slots.extend([worker] * TASKS_PER_WORKER)
            continue
        index, worker = pending.pop(ref)
        try:
            finished[index] = _result(ray, ref, f"{job.item_name} {items[index]}")
        except Exception as exc:  # raised once the items before it are yielded
            finished[index] = _Failed(exc)
        free_slots.append(worker)
        while next_to_yield in finished:
            result = finished.pop(next_to_yield)
            if isinstance(result, _Failed):
                raise result.error
            yield result
            next_to_yield += 1


class _Failed:
    """An item whose work raised ``error``."""

    def __init__(self, error: Exception):
        self.error = error


def _result(ray: ModuleType, ref, what: str):
    """``ray.get(ref)``, with the job's own exception raised as itself."""
    from ray.exceptions import RayActorError, RayTaskError

    try:
        return ray.get(ref)
    except RayTaskError as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, BaseException):
            raise cause from None
        raise
    except RayActorError as exc:
        raise ClusterError(f"{what}: its Ray worker died and could not be restarted "
                           f"({_first_line(exc)})") from None


def _describe(resources: dict) -> str:
    shown = {"num_cpus": "CPU", "num_gpus": "GPU", "CPU": "CPU", "GPU": "GPU"}
    return ", ".join(f"{value:g} {shown[key]}" for key, value in resources.items() if key in shown) or "nothing"


def _join_failure(exc: BaseException) -> str:
    import ray.exceptions

    auth_error = getattr(ray.exceptions, "AuthenticationError", ())  # absent from older Ray
    if isinstance(exc, auth_error) or isinstance(exc.__cause__, auth_error):
        return ("it asks for an authentication token; set RAY_AUTH_MODE=token and RAY_AUTH_TOKEN (or "
                "RAY_AUTH_TOKEN_PATH) to the head's token")
    return _first_line(exc)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else exc.__class__.__name__
