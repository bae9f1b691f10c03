"""Batched inverses of low-level controllers: ``derive_inverse`` and its methods.

- ``derive``: ``Inverse``, ``derive_inverse`` and ``registry()``, the one table of methods
  (each says through ``applies_to`` whether it inverts a declared controller, and why not);
- ``problem``: the forward maps the methods invert (``ForwardMap`` of explicit policies,
  ``ImplicitMap`` of implicit ones);
- ``analytic``, ``adam``, ``numerical``: the methods for explicit policies;
- ``implicit``, ``auxiliary_lp``: the methods for implicit policies (``dual_lp``, ``kkt``);
- ``trajectory``: the trajectory-level inverse behind ``Inverse.solve_trajectory`` (the
  windows of one episode solved jointly under a smoothness prior);
- ``base``: the contract every method shares, ``InverseResult``, and the goal prior and
  Laplace uncertainty every method reports through it.
"""

from .base import InverseResult
from .derive import METHODS, Inverse, derive_inverse, registry, warn_if_unidentifiable

__all__ = ["derive_inverse", "Inverse", "InverseResult", "METHODS", "registry",
           "warn_if_unidentifiable"]
