"""Time on the road: traversal times observed in matched traces, speed profiles learned from them, and the
semi-Markov duration model (seed section 3.4) that turns a route into a duration distribution.

``bands``       departure time bands (local hour × day type)
``traversals``  how long each whole segment of a matched, timed trace took (moving and standing apart)
``profiles``    expected time per segment and band, shrunk toward the posted-speed default by the data
``durations``   per-segment duration moments (first and second), a trip's shared pace, route distributions
"""
