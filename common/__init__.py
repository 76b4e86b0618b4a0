"""What every floor of the package may import (``slam``, ``vision``, ``navigation``,
``hardware`` and ``server`` alike): the config-file validator (:mod:`common.config`) and the
user's directories (:mod:`common.paths`). It imports none of them."""
