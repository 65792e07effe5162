"""Offline training jobs and the executors they fan out over."""
