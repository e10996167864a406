"""The float64 ground truth, independent of everything else in the package.

``quadrature``: adaptive float64 quadrature of the single-scattering integral (no exponential integral, no
Dr.Jit, no Mitsuba), with its method and accuracy in its docstring. Tests and ``airlight bench`` compare
the kernels against it. ``rays``: the named classes of hard random rays (seeded) that tests and scripts
draw, what a comparison with the reference excludes, and the documented bounds. ``media``: the same
integral through several media (fog boxes in an ambient medium), the light's and the camera's path
each crossing them.

May import: NumPy and SciPy only; nothing of the package, so that it stays an independent truth.
"""
from mitsuba_airlight.reference.quadrature import (  # noqa: F401  (the layer's public functions)
    case_arguments, closest_approach, inscatter, inscatter_batch, inscatter_case, phase_hg,
    phase_isotropic, phase_rayleigh, spot_falloff)
