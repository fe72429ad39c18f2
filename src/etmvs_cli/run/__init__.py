"""How per-view work is executed: in this process (inline or in threads) or on a Ray cluster.

Depth estimation and fusion hand :func:`map_views` a :class:`ViewJob` (a set-up per worker and a
function of one view) and get the results back in view order, whichever executor ran them::

    job = ViewJob(setup=partial(load_model, options), work=estimate_view, device=options.device)
    for result in map_views(job, views, options.cluster):
        ...
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from etmvs_cli.run.job import CLUSTERS, ClusterOptions, ViewJob
from etmvs_cli.run.local import intra_op_threads, ordered_map, run_local

__all__ = ["CLUSTERS", "ClusterOptions", "ViewJob", "intra_op_threads", "map_views", "ordered_map"]


def map_views(job: ViewJob, items: Iterable, cluster: ClusterOptions | None = None, threads: int = 1) -> Iterator:
    """``job.work(state, item)`` for each item, in the order of ``items``.

    ``cluster`` picks the executor (default: this process); ``threads`` is how many items this
    process runs at once when it is the executor. An exception of the job is raised as itself
    where its item is reached.
    """
    cluster = cluster or ClusterOptions()
    cluster.validate()
    if cluster.distributed:
        from etmvs_cli.run.ray_cluster import run_on_ray

        return run_on_ray(job, items, cluster)
    return run_local(job, items, threads)
