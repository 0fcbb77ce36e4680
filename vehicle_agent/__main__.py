from vehicle_agent.cli import entry_point

entry_point()
