"""Entry point of ``python -m tripod.mesh``; the command is :mod:`tripod.cli.mesh`."""

from tripod.cli.mesh import main

if __name__ == "__main__":
    main()
