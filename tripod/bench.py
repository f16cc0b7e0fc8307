"""Entry point of ``python -m tripod.bench``; the command is :mod:`tripod.cli.bench`."""

from tripod.cli.bench import main

if __name__ == "__main__":
    main()
