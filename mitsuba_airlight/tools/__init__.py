"""The tools on top: the ``airlight`` command line and what it drives.

``cli`` (the parser and ``main``), ``options`` (the options every subcommand shares), ``render`` (scene loading with overrides, multi-pass rendering,
``compare``), ``bench`` (speed against error, frame times), ``fit`` (inverse rendering), ``animate``
(long runs), ``dataset`` (training sets, in-process or on Ray), ``io`` (EXR/PNG/JSON, atomic writes),
``metrics`` (image comparison), ``progress`` (the tqdm bars).

May import: every other layer of the package (and the registration in ``mitsuba_airlight``).
"""
