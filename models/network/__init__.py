"""Road networks: directed segments and turns (``roads``), their features, the turn graph the MaxEnt
model runs on, routing on it, synthetic cities and geodesy."""
