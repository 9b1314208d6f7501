"""The ``prismdepth`` command: it wires the parts (the simulator's camera into the daemon, for one).

* :mod:`~prismdepth.cli.main` -- the subcommands;
* :mod:`~prismdepth.cli.echo` -- ``prismdepth echo``; :mod:`~prismdepth.cli.snapshot` -- ``prismdepth snapshot``.
"""

from .main import main

__all__ = ["main"]
