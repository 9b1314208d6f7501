"""The conventional-stereo baselines the product is compared with (papers 001-003).

* :mod:`~prismdepth.baselines.virtual_stereo` -- the halves as two calibrated pinhole cameras, SGBM;
* :mod:`~prismdepth.baselines.angle_per_pixel` -- angle-per-pixel triangulation (paper 003);
* :mod:`~prismdepth.baselines.errormodel` -- the measured-to-true polynomial of paper 001;
* :mod:`~prismdepth.baselines.paper_lookup` -- the paper's own 8-sample lookup;
* :mod:`~prismdepth.baselines.methods` -- every method behind one call (``prismdepth depth --method``).

See ``daemon/docs/baselines.md``.
"""
