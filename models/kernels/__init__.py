"""Compiled inner loops (numba), by concern: ``triangular`` (sparse triangular solves and the LU of I − M),
``logs`` (a vectorised log), ``turns`` (sums over turns, rewards), ``heap`` and ``paths`` (shortest paths with
one heap and one relaxation), ``trees`` (best-path trees, the spectral bound), ``posterior`` (the destination
posterior and its answers). Callers use ``from models import kernels`` and ``kernels.<name>``; each loop's
meaning lives with its caller in ``models.maxent``, ``models.network`` or ``models.matching``. Kernels take a
matrix or graph whole, as one named tuple: ``Sparse`` (a CSR/CSC matrix; the turn graph with its costs),
``Triangle`` (a factor and its inverse diagonal), ``Landmarks`` and ``GreatCircle`` (a search's bounds)."""

from models.kernels.heap import heap_pop, heap_push
from models.kernels.logs import gather_log, log_positive, unpermute_within
from models.kernels.paths import (
    GreatCircle,
    Landmarks,
    astar,
    bound_to_set,
    cheapest_to_any,
    feasible_potential,
    one_to_all,
    relax,
    search_arrays,
    set_bounds,
)
from models.kernels.posterior import (
    claim_places,
    pooled_median,
    posterior_probability,
    posterior_ratio,
    trip_length_weighted,
    weiszfeld,
)
from models.kernels.sparse import Sparse, compressed
from models.kernels.trees import power_bound, sums_to_targets, tree_feature_sums, tree_path_sums
from models.kernels.triangular import (
    Triangle,
    backward_gather,
    backward_gather_log,
    backward_gather_many_rows,
    backward_gather_rows,
    forward_gather_log,
    forward_scatter,
    forward_scatter_many,
    inherit_labels,
    lu_numeric,
    subtree_sizes,
    turn_matrix_data,
)
from models.kernels.turns import reweighted_costs, trip_expected_features, turn_rewards

__all__ = [
    "GreatCircle", "Landmarks", "Sparse", "Triangle", "astar", "backward_gather", "backward_gather_log",
    "backward_gather_many_rows", "backward_gather_rows", "bound_to_set", "cheapest_to_any", "claim_places",
    "compressed", "feasible_potential", "forward_gather_log", "forward_scatter", "forward_scatter_many", "gather_log",
    "heap_pop", "heap_push", "inherit_labels", "log_positive", "lu_numeric", "one_to_all", "pooled_median",
    "posterior_probability", "posterior_ratio", "power_bound", "relax", "reweighted_costs", "search_arrays",
    "set_bounds", "subtree_sizes", "sums_to_targets", "tree_feature_sums", "tree_path_sums", "trip_expected_features",
    "trip_length_weighted", "turn_matrix_data", "turn_rewards", "unpermute_within", "weiszfeld",
]  # fmt: skip
