"""The simulated rig: scenes, a physically based renderer, simulated capture sets and camera.

* :mod:`~prismdepth.sim.scene` -- planes, spheres, boxes and the dot board;
* :mod:`~prismdepth.sim.render` -- full sensor frames under one LED, through the prism;
* :mod:`~prismdepth.sim.simulate` -- ``prismdepth simulate``: calibration and scene capture sets;
* :mod:`~prismdepth.sim.camera` -- a real-time simulated camera for the daemon (``--sim``);
* :mod:`~prismdepth.sim.score` -- ``prismdepth score``: a depth file against the ground truth.
"""
