"""The options that choose where per-view work runs, shared by depth, fuse and reconstruct."""

from __future__ import annotations

import typer

from etmvs_cli.run import ClusterOptions

CLUSTER_OPT = typer.Option(
    "none", "--cluster",
    help="Where per-view work runs: none (this process) or ray (Ray workers; needs "
         "pip install \"etmvs\\[cluster]\" and the workspace on a file system every node sees).")
RAY_ADDRESS_OPT = typer.Option(
    None, "--ray-address",
    help="HOST:PORT of a running Ray cluster's head (ray start --head), or auto. Default: start a "
         "local Ray instance for this run and shut it down after.")
RAY_ACTORS_OPT = typer.Option(
    0, "--ray-actors",
    help="Ray workers, each loading the inputs once (0: one per GPU of the cluster, else one per "
         "--ray-cpus CPUs).")
RAY_CPUS_OPT = typer.Option(
    2, "--ray-cpus", help="CPUs each CPU-only Ray worker reserves, and its PyTorch thread count.")


def cluster_options(cluster: str, ray_address: str | None, ray_actors: int, ray_cpus: int) -> ClusterOptions:
    """The :class:`ClusterOptions` the four options above describe (checked)."""
    options = ClusterOptions(backend=cluster, address=ray_address, actors=ray_actors, cpus_per_actor=ray_cpus)
    options.validate()
    return options
