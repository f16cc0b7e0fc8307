"""tripod: a differentiable pure-JAX FEM simulator of a cable-driven three-legged soft robot."""

__version__ = "0.1.0"
