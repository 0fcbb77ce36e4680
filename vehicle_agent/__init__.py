"""Everything one intelligent vehicle runs: clock, scenario replay, perception, prediction,
codec, transport and the agent loop."""
