"""Serving-side services: the predictor facade over cached solver state."""
