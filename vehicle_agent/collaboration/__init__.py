"""Collaboration layer: prediction map, alignment, association and late fusion of shared forecasts."""
