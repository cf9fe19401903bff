"""lagrax: differentiable manipulator dynamics in JAX.

The physics lives in `lagrax.dynamics`, controllers and rollouts in `lagrax.control`, costs,
tuners and identification in `lagrax.optimize`. This package holds only the version and the
command line.
"""

__version__ = "0.1.0"
