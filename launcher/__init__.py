"""Launches and evaluates multi-vehicle runs: scenario setup, agent processes and scoring."""
