"""``python -m prefekf``: the command-line interface (as the ``prefekf`` command)."""

from .cli import main

main()
