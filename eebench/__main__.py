"""``python -m eebench``: the CLI."""

from eebench.cli import main

main()
