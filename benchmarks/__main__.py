"""Run every benchmark: ``python -m benchmarks`` (``make bench``)."""

from benchmarks import core, matching, network

if __name__ == "__main__":
    network.main([])
    core.main([])
    matching.main([])
