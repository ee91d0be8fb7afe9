"""``lidarreg.datasets``: an alias of :mod:`lidarreg.data.datasets` (the dataset readers).

``import lidarreg.datasets`` gives the module :mod:`lidarreg.data.datasets` itself, so both paths name the
same functions and classes.
"""

from lidarreg._alias import alias

alias(__name__, "lidarreg.data.datasets")
