"""Entry point of ``python -m tripod.sim``; the command is :mod:`tripod.cli.sim`."""

from tripod.cli.sim import main

if __name__ == "__main__":
    main()
