"""Domain errors of the numerical core. The service maps them to HTTP problems in one place."""


class ProcabError(Exception):
    """Base class of every error procab raises on purpose."""


class NetworkError(ProcabError):
    """A road network is malformed or cannot be built from the given parts."""


class EmptyNetworkError(NetworkError):
    """No drivable, strongly connected road network is left after filtering."""


class DivergentRewardError(ProcabError):
    """The rewards make the partition function infinite: some cycle of turns is not costly enough."""
