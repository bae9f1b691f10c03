"""Batched inverses of low-level controllers: ``derive_inverse`` and its methods.

- ``derive``: ``Inverse``, ``derive_inverse`` and ``registry()``, the one table of methods
  (each says through ``applies_to`` whether it inverts a declared controller, and why not);
- ``problem``: the forward maps the methods invert (``ForwardMap`` of explicit policies,
  ``ImplicitMap`` of implicit ones);
- ``analytic``, ``adam``, ``numerical``: the methods for explicit policies;
- ``implicit``, ``auxiliary_lp``: the methods for implicit policies (``dual_lp``, ``kkt``);
- ``trajectory``: the trajectory-level inverse behind ``Inverse.solve_trajectory`` (the
  windows of one episode solved jointly under a smoothness prior);
- ``contract``: what every method shares (``InverseMethod``, ``MethodSettings``,
  ``Batch``); ``result``: ``InverseResult``; ``identifiability``: the rank of the goal the
  data determine; ``priors``: goal priors, the noise weighting and the Laplace uncertainty
  every method reports (``base`` re-exports all four, as before the split).
"""

from .derive import METHODS, Inverse, derive_inverse, registry, warn_if_unidentifiable
from .result import InverseResult

__all__ = ["derive_inverse", "Inverse", "InverseResult", "METHODS", "registry",
           "warn_if_unidentifiable"]
