r"""Nonlinear solvers for the discrete HJB / Monge-Ampere system.

The unknown is :math:`v = u - \tfrac12|x|^2` at every vertex; the discrete
equation at a vertex is :math:`\mu_i(v) = \kappa`, where :math:`\mu_i` is the
discrete HJB value (3.14)/(3.32) (the residual :math:`\mathbf R` of (3.36)) and
:math:`\kappa` a scalar.

Why a scalar :math:`\kappa`
---------------------------
With the Neumann condition the matrix :math:`\mathbf A(\mathcal C)` of (3.38)
has the constants as null space (zero row sums) and, as the thesis observes,
the discrete right-hand side is not in its range: discrete mass balance does
not hold exactly.  The thesis's regularised iteration (3.39) then drifts by a
constant per step, :math:`(\lambda I + \mathbf A)\,c\mathbf 1 = \lambda c\mathbf 1`,
while its residual settles at the constant :math:`-\lambda c`; it stops when the
residual no longer changes.  What it reaches is therefore the solution of
:math:`\mu_i(v) = \kappa` for all :math:`i`, :math:`v` up to a constant -- as many
equations as unknowns, :math:`\kappa = O(h^2)` fixed by the discrete
compatibility.  The default solver computes exactly that pair directly.

Methods
-------
``"newton"`` (default)
    Policy iteration on the singular Neumann system with the null space
    handled by pinning: each step solves
    :math:`K\,\delta v - \delta\kappa\,\mathbf 1 = \kappa - \mu(v)` with
    :math:`\delta v_p = 0` at one vertex :math:`p`, using two solves with the
    non-singular M-matrix :math:`\hat K = K + s\,e_pe_p^T`:
    :math:`\delta v = y_1 + \delta\kappa\,y_2`, :math:`\hat K y_1 = \kappa-\mu`,
    :math:`\hat K y_2 = \mathbf 1`, :math:`\delta\kappa = -y_{1,p}/y_{2,p}`
    (direct solver); with multigrid, one solve with the shifted
    :math:`K + \varepsilon I` instead (see :func:`_null_space_step`).
    :math:`K = L_A - \beta\cdot\nabla_h` linearises also the lagged
    :math:`f = \rho/\rho'(\nabla u)`: by the envelope theorem
    :math:`\partial\mu/\partial H = -A` and
    :math:`\partial\mu/\partial(\nabla u) = -(\det A\,f)^{1/n}\nabla\log\rho'`,
    so :math:`\beta = (\det A\,f)^{1/n}\nabla\log\rho'(\nabla u)`, discretised
    by central differences where they keep :math:`K` an M-matrix and upwind
    elsewhere (normal components vanish on faces, where
    :math:`\partial_n v = 0`).  A backtracking line search on the
    RMS of :math:`\mu - \kappa` globalises the step; coarse-to-fine
    (nested) iteration provides the initial guess.
``"policy"``
    The same without the density linearisation and without nesting: plain
    policy iteration (Howard's algorithm) with lagged :math:`f`, i.e. (3.37)-(3.38)
    with the null space handled directly instead of through :math:`\lambda`.
``"thesis"``
    Algorithm 1 of the thesis: regularised policy iteration (3.39) with the
    adaptive :math:`\lambda` and its stopping rules.

Norms
-----
:math:`\|\cdot\|` is the root mean square over the vertices (a discrete
:math:`L^2` norm on the unit domain), for residuals and for
:math:`\mathbf U^{(m+1)}-\mathbf U^{(m)}` alike.
"""

from .driver import solve
from .follow import follow
from .newton import NULL_SPACE_SHIFT, policy_iteration
from .options import METHODS, NewtonOptions, ThesisOptions, default_tol, make_options
from .problem import Problem, State, Timer
from .result import GridResult, IterationRecord
from .status import EXIT_CODES, Status
from .thesis import thesis_algorithm

__all__ = ["follow", "NewtonOptions", "ThesisOptions", "IterationRecord", "GridResult", "METHODS", "solve",
           "policy_iteration", "thesis_algorithm", "Problem", "State", "Timer", "default_tol", "make_options",
           "NULL_SPACE_SHIFT", "Status", "EXIT_CODES"]
