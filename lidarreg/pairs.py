"""``lidarreg.pairs``: an alias of :mod:`lidarreg.data.pairs` (the pair protocols).

``import lidarreg.pairs`` gives the module :mod:`lidarreg.data.pairs` itself, so both paths name the
same functions and classes.
"""

from lidarreg._alias import alias

alias(__name__, "lidarreg.data.pairs")
