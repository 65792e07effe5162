"""Run every benchmark: ``python -m benchmarks`` (``make bench``)."""

from benchmarks import network

if __name__ == "__main__":
    network.main()
