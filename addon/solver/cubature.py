"""Quadrature rules shared by the form factor and the far links, and by their
compiled kernels.
"""

import numpy as np

# Symmetric 7-point rule of degree 5 on the triangle (Dunavant 1985, Table 5):
# barycentric coordinates (3 per point) and weights summing to 1.
_a1, _b1 = 0.059715871789770, 0.470142064105115
_a2, _b2 = 0.797426985353087, 0.101286507323456
TRIANGLE_BARY = np.array(
    [
        [1 / 3, 1 / 3, 1 / 3],
        [_a1, _b1, _b1],
        [_b1, _a1, _b1],
        [_b1, _b1, _a1],
        [_a2, _b2, _b2],
        [_b2, _a2, _b2],
        [_b2, _b2, _a2],
    ]
)
TRIANGLE_W = np.array([0.225] + [0.132394152788506] * 3 + [0.125939180544827] * 3)

# Gauss-Legendre orders an edge range of the form factor may use; its planner
# picks the cheapest (segments x order) that meets the error target.
GL_ORDERS = (2, 3, 4, 6, 8, 12)
