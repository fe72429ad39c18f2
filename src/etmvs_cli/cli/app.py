"""The Typer application object that every command module registers on."""

import typer

app = typer.Typer(
    name="etmvs",
    help="Photos to coloured point clouds and meshes, with ET-MVSNet depth estimation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
