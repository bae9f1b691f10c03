"""Declarations: what a user writes down about the low level, in CasADi symbols.

One module per box of the architecture:

- ``dynamics``: ``Dynamics``, the discrete-time step ``s' = f(s, a, p)`` (``linear``,
  ``from_ode``);
- ``explicit``: ``ExplicitPolicy``, a controller in closed form ``a = f(s, u, p)``;
- ``implicit``: ``ImplicitPolicy``, a controller that solves an LP, QP or NLP, and its
  ``Constraint`` rows;
- ``from_cvxpy``: the cvxpy front end behind ``ImplicitPolicy.from_cvxpy``
  (``translate_cvxpy``, ``SUPPORTED_ATOMS``);
- ``forward``: the implicit forward solve, batched (``ImplicitPolicy.evaluate`` and the
  implicit inverse methods share it);
- ``checks``: ``check_finite_constants``, run by ``derive_inverse`` on every declaration.

Importing this package loads neither cvxpy nor the forward solve's scipy.sparse: those two
modules are imported when first used.
"""

from ._symbols import Symbolic
from .checks import check_finite_constants
from .dynamics import Dynamics
from .explicit import ExplicitPolicy
from .implicit import Constraint, ImplicitPolicy

__all__ = ["Dynamics", "ExplicitPolicy", "ImplicitPolicy", "Constraint", "Symbolic",
           "check_finite_constants"]
