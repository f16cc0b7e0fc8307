"""Compatibility of brax 0.14.2 with the installed jax.

brax 0.14.2's ``ppo.train`` (and ``brax.training.pmap``) call ``jax.device_put_replicated``,
which jax ≥ 0.10 removed (google/brax#671; fixed upstream after 0.14.2). :func:`patch_jax`
installs an equivalent — stack the value once per device and place it with a sharding over a
one-axis mesh named like brax's pmap axis (``'i'``; another name recompiled the training epoch
in a probe) — only when jax lacks the function. Idempotent; call it before ``ppo.train``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_AXIS = "i"


def device_put_replicated(x, devices):
    """Replicate every leaf of ``x`` along a new leading axis, one slice per device."""
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated needs at least one device")
    mesh = jax.sharding.Mesh(np.array(devices), (_AXIS,))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(_AXIS))

    def rep(a):
        a = jnp.asarray(a)
        return jax.device_put(jnp.broadcast_to(a[None], (len(devices),) + a.shape), sharding)

    return jax.tree_util.tree_map(rep, x)


def patch_jax() -> bool:
    """Install :func:`device_put_replicated` as ``jax.device_put_replicated`` if missing.
    Returns True when it patched."""
    try:
        jax.device_put_replicated  # noqa: B018
        return False
    except AttributeError:
        pass
    jax.device_put_replicated = device_put_replicated
    return True
