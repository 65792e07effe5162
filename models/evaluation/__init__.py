"""Measuring models: scores, metrics, the baselines and trivial answers, the shared predictor interface
and the planted-driver simulator."""
