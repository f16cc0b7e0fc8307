"""Entry point of ``python -m tripod.eval``; the command is :mod:`tripod.cli.eval`."""

from tripod.cli.eval import main

if __name__ == "__main__":
    main()
