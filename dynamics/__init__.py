"""lagrax.dynamics: serial chains, Lagrangian dynamics by autodiff, and the MJX bridge."""

from lagrax.dynamics import lie
from lagrax.dynamics.chain import (
    PRISMATIC,
    REVOLUTE,
    Chain,
    body_jacobian,
    forward_kinematics,
    link_poses,
    make_chain,
    planar_two_link,
    random_chain,
    space_jacobian,
)
from lagrax.dynamics.lagrangian import (
    LagrangianSystem,
    bias,
    cholesky_solve,
    coriolis_matrix,
    forward_dynamics,
    gravity,
    inverse_dynamics,
    kinetic_energy,
    lagrangian,
    mass_matrix,
    potential_energy,
)

__all__ = [
    "PRISMATIC",
    "REVOLUTE",
    "Chain",
    "LagrangianSystem",
    "bias",
    "body_jacobian",
    "cholesky_solve",
    "coriolis_matrix",
    "forward_dynamics",
    "forward_kinematics",
    "gravity",
    "inverse_dynamics",
    "kinetic_energy",
    "lagrangian",
    "lie",
    "link_poses",
    "make_chain",
    "mass_matrix",
    "planar_two_link",
    "potential_energy",
    "random_chain",
    "space_jacobian",
]
