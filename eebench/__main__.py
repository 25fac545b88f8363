"""``python -m eebench`` runs the CLI."""

from eebench.cli import main

if __name__ == "__main__":
    main()
