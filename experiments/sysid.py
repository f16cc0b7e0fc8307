"""System identification script: the same command line as ``python -m tripod.sysid``.

    python experiments/sysid.py generate --scene leg --kind dynamic --E 9000 --out leg.npz
    python experiments/sysid.py fit leg.npz --fit E nu --init E=27000
"""

from tripod.cli.sysid import main

if __name__ == "__main__":
    main()
