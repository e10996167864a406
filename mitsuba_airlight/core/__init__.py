"""The core math: Dr.Jit kernels of the air-light integral, knowing nothing of Mitsuba scenes.

``special`` (E1, e^z E1, Ei for real and complex Dr.Jit arrays, each region with its measured accuracy),
``angular`` (Gauss nodes, Bessel moments and exponential product weights of the residual fit, HG and spot
falloff in closed form, spot-cone crossings), ``dual`` (the closest-approach geometry of a ray segment and
the reduced dual formulation itself).

May import: Dr.Jit, NumPy and ``mitsuba_airlight.errors``; nothing else of the package.
"""
