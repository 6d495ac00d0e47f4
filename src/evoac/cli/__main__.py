"""`python -m evoac.cli`, as `python -m evoac`."""

from evoac.cli import main

main()
