"""prismdepth: depth from one camera, a right-angle prism and three LEDs.

The data flow, one module per stage: :mod:`~prismdepth.optics` (pure ray
optics), :mod:`~prismdepth.rig` (the rig description), :mod:`~prismdepth.scene`
and :mod:`~prismdepth.render` (the simulated rig), :mod:`~prismdepth.capture`
(the ``prismdepth.capture/1`` interchange format), :mod:`~prismdepth.design`
(design figures of a rig) and :mod:`~prismdepth.cli` (the ``prismdepth``
command).
"""

__version__ = "0.1.0"

# Before any kernel module is imported: numba picks its cache directory when a function is decorated.
from . import _numbacache  # noqa: E402

_numbacache.use_keyed_cache()
