"""What an executor runs (a :class:`ViewJob`) and where it runs it (:class:`ClusterOptions`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

from etmvs_cli.errors import InputError

State = TypeVar("State")
Item = TypeVar("Item")
Result = TypeVar("Result")

#: ``--cluster`` values: ``none`` runs in this process, ``ray`` on a Ray cluster.
CLUSTERS = ("none", "ray")


@dataclass(frozen=True)
class ViewJob(Generic[State, Item, Result]):
    """Independent work per item (a view), as every executor runs it.

    ``setup()`` is called once per worker before its first item and gives the worker's state
    (a network on its device, an open workspace); ``work(state, item)`` gives the item's result
    and must not depend on which worker runs it or on earlier items, so that a result computed
    again after a worker died is the same. On a cluster both are pickled and sent to the
    workers: module-level functions or ``functools.partial`` of them, with absolute paths.
    ``device`` is the work's ``--device`` (``auto``, ``cpu``, ``cuda``): with anything but
    ``cpu``, cluster workers reserve one GPU each where the cluster has GPUs. ``item_name``
    names an item in error messages.
    """

    setup: Callable[[], State]
    work: Callable[[State, Item], Result]
    device: str = "cpu"
    item_name: str = "view"


@dataclass
class ClusterOptions:
    """Where per-view work runs.

    - ``backend``: ``"none"`` (this process) or ``"ray"``.
    - ``address``: ``HOST:PORT`` of a running Ray cluster's head (``ray start --head``), or
      ``"auto"`` for the one started on this machine; ``None`` starts a local Ray instance for
      the run and shuts it down after.
    - ``actors``: workers to start (0: one per GPU where the cluster has GPUs and the device
      allows them, else one per ``cpus_per_actor`` CPUs of the cluster).
    - ``cpus_per_actor``: CPUs each CPU worker reserves; also its PyTorch thread count.
    - ``max_restarts``: how often a worker that died (killed process, lost node) is started
      again; its unfinished items are retried as often.
    - ``start_timeout_s``: how long to wait for the first worker to come up.
    """

    backend: str = "none"
    address: str | None = None
    actors: int = 0
    cpus_per_actor: int = 2
    max_restarts: int = 3
    start_timeout_s: float = 300.0

    @property
    def distributed(self) -> bool:
        return self.backend != "none"

    def validate(self) -> None:
        if self.backend not in CLUSTERS:
            raise InputError(f"--cluster must be one of {', '.join(CLUSTERS)}, got {self.backend!r}")
        if self.address is not None and not self.distributed:
            raise InputError("--ray-address needs --cluster ray")
        if self.actors < 0:
            raise InputError(f"--ray-actors must be 0 (automatic) or more, got {self.actors}")
        if self.cpus_per_actor < 1:
            raise InputError(f"--ray-cpus must be at least 1, got {self.cpus_per_actor}")
        if self.max_restarts < 0:
            raise InputError(f"max_restarts must be 0 or more, got {self.max_restarts}")
        if self.distributed:
            from etmvs_cli.run.ray_cluster import check_reachable, import_ray

            import_ray(local=self.address is None)
            if self.address is not None:
                check_reachable(self.address)
