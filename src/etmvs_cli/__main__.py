"""``python -m etmvs_cli`` runs the command line."""

from etmvs_cli.cli import main

main()
