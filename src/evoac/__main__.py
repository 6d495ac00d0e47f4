"""`python -m evoac`: the CLI, for machines where the `evoac` script is not on PATH."""

from evoac.cli import main

main()
