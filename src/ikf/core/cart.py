"""The rail cart's exact zero-order-hold discretisation, in NumPy.

The cart is the double integrator :math:`\\ddot x = a`; held over a step ``h`` the
acceleration moves the state ``[x, v]`` by

.. math::
    A = \\begin{bmatrix} 1 & h \\\\ 0 & 1 \\end{bmatrix}, \\quad
    B = \\begin{bmatrix} h^2 / 2 \\\\ h \\end{bmatrix}.

:func:`ikf.models.rig.cart_system` builds the same block with python-control's ``c2d``
(a test holds the two equal); this closed form is what the rig FMU runs, so that FMU
needs NumPy only.
"""

from __future__ import annotations

import numpy as np

from ikf.core.checks import check_scalar


def cart_matrices(dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of the zero-order-hold cart for a step of ``dt_s`` seconds.

    Returns
    -------
    A : ndarray, shape (2, 2)
    B : ndarray, shape (2, 1)
    """
    h = check_scalar("dt_s", dt_s, positive=True)
    return np.array([[1.0, h], [0.0, 1.0]]), np.array([[0.5 * h * h], [h]])
