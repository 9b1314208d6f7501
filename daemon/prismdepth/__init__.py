"""prismdepth: depth from one camera, a right-angle prism and three LEDs.

The data flow, one module per stage: :mod:`~prismdepth.optics.prism` (pure ray
optics), :mod:`~prismdepth.optics.rig` (the rig description), :mod:`~prismdepth.sim.scene`
and :mod:`~prismdepth.sim.render` (the simulated rig), :mod:`~prismdepth.formats.capture`
(the ``prismdepth.capture/1`` interchange format), :mod:`~prismdepth.optics.design`
(design figures of a rig) and :mod:`~prismdepth.cli.main` (the ``prismdepth``
command).
"""

__version__ = "0.1.0"

# Before any kernel module is imported: numba picks its cache directory when a function is decorated.
from . import _numbacache  # noqa: E402

_numbacache.use_keyed_cache()
