"""The core math: Dr.Jit kernels of the air-light integral, knowing nothing of Mitsuba scenes.

``special`` (E1, e^z E1, Ei for real and complex Dr.Jit arrays, each region with its measured accuracy),
``angular`` (Gauss nodes, Bessel moments and exponential product weights of the residual fit, HG and spot
falloff in closed form, spot-cone crossings), ``geometry`` (the closest approach of a ray and a light),
``light`` (one light as the formulation receives it: position, angular function, cones, lit intervals,
fit plan) and ``dual`` (the reduced dual formulation itself, in named stages).

May import: Dr.Jit, NumPy and ``mitsuba_airlight.errors``; nothing else of the package.
"""
