"""The Typer application object that every command module registers on."""

import typer

app = typer.Typer(
    name="etmvs",
    help="Photos to coloured point clouds and meshes, with ET-MVSNet depth estimation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _print_version(value: bool) -> None:
    if value:
        from etmvs_cli import __version__

        typer.echo(f"etmvs {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Photos to coloured point clouds and meshes, with ET-MVSNet depth estimation."""
    from etmvs_cli.heap import reuse_freed_memory

    # A process of ours is one long job: reusing freed heap blocks instead of unmapping them
    # saves millions of page faults in the CPU forward pass (see heap.py).
    reuse_freed_memory()
