"""Model-free calibration: dot-board frames at known distances in, look-up tables out.

* :mod:`~prismdepth.calib.dots` -- dot detection;
* :mod:`~prismdepth.calib.grid` -- linking dots into the board's grid, indexed from the reference dot;
* :mod:`~prismdepth.calib.lattice` -- interpolation on the dot lattice;
* :mod:`~prismdepth.calib.build` -- samples and the dense tables, leave-one-distance-out;
* :mod:`~prismdepth.calib.run` -- ``prismdepth calibrate``: a capture set in, a table set and report out;
* :mod:`~prismdepth.calib.live` -- ``prismdepth calibrate --live``: capture and calibrate on the rig.

No optical model is used (``daemon/docs/calibration.md``).
"""
