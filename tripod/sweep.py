"""Entry point of ``python -m tripod.sweep``; the command is :mod:`tripod.cli.sweep`."""

from tripod.cli.sweep import main

if __name__ == "__main__":
    main()
