"""Entry point of ``python -m tripod.train``; the command is :mod:`tripod.cli.train`."""

from tripod.cli.train import main

if __name__ == "__main__":
    main()
