"""``lidarreg.sim``: an alias of :mod:`lidarreg.data.sim` (the LiDAR simulator).

``import lidarreg.sim`` gives the module :mod:`lidarreg.data.sim` itself, so both paths name the
same functions and classes.
"""

from lidarreg._alias import alias

alias(__name__, "lidarreg.data.sim")
