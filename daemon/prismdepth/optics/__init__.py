"""The optical model of the rig: a pinhole camera behind a dispersive right-angle prism.

* :mod:`~prismdepth.optics.prism` -- ray optics (refraction, TIR, Fresnel losses, dispersion);
* :mod:`~prismdepth.optics.rig` -- the rig file: camera, prism pose, LEDs, sensor;
* :mod:`~prismdepth.optics.design` -- design figures of a rig (``prismdepth design``).

Only the simulator and the design tool use it. Calibration and the daemon never do: the
tables are built from the board alone and read without a model (the import contracts in
``pyproject.toml`` check it on every test run).
"""
