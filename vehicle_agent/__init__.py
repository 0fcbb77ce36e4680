"""Everything one intelligent vehicle runs: clock, scenario replay, perception, prediction,
codec, transport and the agent loop."""

import os as _os

from vehicle_agent import compiled as _compiled

try:
    # before any module imports numba; keyed by the kernels' sources (see `vehicle_agent.compiled`)
    _os.environ.setdefault("NUMBA_CACHE_DIR", _compiled.cache_dir())
except RuntimeError:  # no home directory: numba's own default applies
    pass
