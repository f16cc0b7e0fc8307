"""The command-line front ends, one module per job, all with the conventions of
:mod:`tripod.cli.common` (``--out``, ``--seed``, ``--no-progress``; exit code 2 and one line
naming the problem on bad arguments or files).

=================  ==========================  =====================================
command            console script              module
=================  ==========================  =====================================
``tripod.train``   ``tripod-train``            :mod:`tripod.cli.train`
``tripod.eval``    ``tripod-eval``             :mod:`tripod.cli.eval`
``tripod.sim``     ``tripod-sim``              :mod:`tripod.cli.sim`
``tripod.bench``   ``tripod-bench``            :mod:`tripod.cli.bench`
``tripod.sweep``   ``tripod-sweep``            :mod:`tripod.cli.sweep`
``tripod.sysid``   ``tripod-sysid``            :mod:`tripod.cli.sysid`
``tripod.mesh``    ``tripod-mesh``             :mod:`tripod.cli.mesh`
=================  ==========================  =====================================

brax is imported here first, with stdout held: ``mujoco.mjx`` (a brax dependency) prints
"Failed to import warp" at import when the optional ``warp`` package is absent, a notice a
command-line user should not see before every command.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    import brax  # noqa: F401
