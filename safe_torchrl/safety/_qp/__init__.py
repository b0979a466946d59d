"""Private implementation of :mod:`safe_torchrl.safety.qp`: import the public names from there.

One concern per module, each depending only on the ones above it:

* ``_tolerances``      relative tolerances, the compute precision, the certificate thresholds
* ``_checks``          the input contract (shapes, dtypes, devices, finite values) and the
                       gradient side of broadcasting
* ``_whitening``       Q = L Lᵀ and the change of variables ẑ = Lᵀ z
* ``_problem``         a batch of QPs in the solvers' batch-last layout; the active-set result type
* ``_subsets``         index tables of the candidate active sets (subsets of ≤ n rows)
* ``_active_set``      the batched dual active-set method (Goldfarb–Idnani)
* ``_enumeration``     exhaustive enumeration of the candidate active sets
* ``_active_solution`` z and λ on a final active set, refinement, solves with its KKT matrix
* ``_kkt``             the KKT certificate (public :func:`kkt_residual` and its batch-last form)
* ``_exact``           the torch exact solve: method choice, certificate, mutual fallback
* ``_native``          the bridge to the compiled CPU kernel (:mod:`safe_torchrl.safety.native`)
* ``_autograd``        the exact backend's autograd function (implicit gradient of the KKT system)
* ``_qpth``            the qpth backend with multiplier recovery and certificate
* ``_solve``           the entry points :func:`solve_qp_full` / :func:`solve_qp` and :class:`QPSolution`

The method is described in ``docs/design/qp_solver.md``.
"""
