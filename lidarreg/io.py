"""``lidarreg.io``: an alias of :mod:`lidarreg.data.io` (the point-file readers and writers).

``import lidarreg.io`` gives the module :mod:`lidarreg.data.io` itself, so both paths name the
same functions and classes.
"""

from lidarreg._alias import alias

alias(__name__, "lidarreg.data.io")
