"""From GPS to segments: HMM map matching (``hmm``), traces, path cleaning and route endpoints."""
