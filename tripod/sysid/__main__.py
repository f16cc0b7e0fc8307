"""Entry point of ``python -m tripod.sysid``; the command is :mod:`tripod.cli.sysid`."""

from tripod.cli.sysid import main

if __name__ == "__main__":
    main()
