"""``lidarreg.augment``: an alias of :mod:`lidarreg.data.augment` (the training augmentation).

``import lidarreg.augment`` gives the module :mod:`lidarreg.data.augment` itself, so both paths name the
same functions and classes.
"""

from lidarreg._alias import alias

alias(__name__, "lidarreg.data.augment")
