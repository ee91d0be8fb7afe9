"""``lidarreg.metrics``: an alias of :mod:`lidarreg.evaluation.metrics` (the registration metrics).

``import lidarreg.metrics`` gives the module :mod:`lidarreg.evaluation.metrics` itself, so both paths name the
same functions and classes.
"""

from lidarreg._alias import alias

alias(__name__, "lidarreg.evaluation.metrics")
