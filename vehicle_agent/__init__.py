"""Everything one intelligent vehicle runs: clock, scenario replay, perception, prediction,
codec, transport and the agent loop."""

import os as _os
from pathlib import Path as _Path

from vehicle_agent import compiled as _compiled

# before any module imports numba (it reads both when loaded); see `vehicle_agent.compiled`
_os.environ.setdefault("NUMBA_CACHE_LOCATOR_CLASSES", _compiled.CACHE_LOCATORS)
if "NUMBA_CACHE_DIR" not in _os.environ:
    try:
        _digest = _compiled.source_digest()
        _os.environ["NUMBA_CACHE_DIR"] = _compiled.cache_dir(_digest)
    except RuntimeError:  # no home directory: numba's own default applies
        pass
    else:
        # here, not at the first warm-up: importing a kernel module already creates its cache
        # directory (numba's cache=True), and the copy is only atomic into a directory not there yet
        _compiled.install_shipped_cache(_Path(_os.environ["NUMBA_CACHE_DIR"]), _digest)
