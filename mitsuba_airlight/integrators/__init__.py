"""The integrator plugins, one per file: ``airlight`` (the analytic integrator) and the baselines
``equiangular``, ``raymarch`` and ``floor``, over the camera-ray walk they share (``common``).
``mitsuba_airlight.register()`` registers them with Mitsuba.

May import: Mitsuba, Dr.Jit, ``mitsuba_airlight.model``, ``mitsuba_airlight.core`` and
``mitsuba_airlight.errors``.
"""
