"""The scene model: what the analytic model reads from a loaded Mitsuba scene.

``scene``: which lights and media there are, which light sits in which medium, validation with
``SceneError`` messages naming the plugin and the parameter, the current (differentiable) parameter values
at every render, and the transport helpers shared by the integrators (medium coefficients, phase
functions, transmittance through null boundaries).

May import: Mitsuba, Dr.Jit, NumPy, ``mitsuba_airlight.core`` and ``mitsuba_airlight.errors``.
"""
