"""Everything one intelligent vehicle runs: clock, scenario replay, perception, prediction,
codec, transport and the agent loop."""

import os as _os
from pathlib import Path as _Path


def _numba_cache_dir() -> str:
    # numba caches compiled kernels next to their sources by default: inside site-packages those
    # files outlive `pip uninstall` and leave a stale `vehicle_agent/` folder that shadows a later
    # editable install. A user cache directory keeps installs clean (numba keys entries by source path).
    base = _os.environ.get("XDG_CACHE_HOME") or str(_Path.home() / ".cache")
    return str(_Path(base) / "collab-late-fusion" / "numba")


try:
    _os.environ.setdefault("NUMBA_CACHE_DIR", _numba_cache_dir())  # before any module imports numba
except RuntimeError:  # no home directory: numba's own default applies
    pass
