"""The natural logarithm of positive normal doubles in SIMD lanes, compiled."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

# NumPy's float64 log is vectorised only for AVX-512 and numba's calls libm once per entry, so logarithms were
# a large share of a log Z(o→·) solve. The reduction and the minimax polynomial
# below are the classic ones of Sun's fdlibm (x = 2^k·m with m in [√2/2, √2), s = (m − 1)/(m + 1), log m =
# 2s + s·R(s²)); written as two branch-free loops that LLVM vectorises (the bit split in integer lanes, the
# polynomial in float lanes; ``error_model="numpy"`` drops the zero-division check that kept numba's loops
# scalar). Within 1 ulp of NumPy's log on positive normal inputs (tests/models/test_partition.py).

_LOG_COEFFICIENTS = (
    6.666666666666735130e-01,
    3.999999999940941908e-01,
    2.857142874366239149e-01,
    2.222219843214978396e-01,
    1.818357216161805012e-01,
    1.531383769920937332e-01,
    1.479819860511658591e-01,
)
_LN2_HI = 6.93147180369123816490e-01  # ln 2 split so that k·_LN2_HI is exact for |k| < 2^11
_LN2_LO = 1.90821492927058770002e-10
_SQRT_HALF_HIGH = 0x3FE6A09E  # the high word of √2/2
_LOG_SHIFT = (0x3FF00000 - _SQRT_HALF_HIGH) << 32  # moves [√2/2, √2) onto one binary exponent
_MANTISSA = (1 << 52) - 1
_TWO_52 = 0x4330000000000000  # the bits of 2^52: adding a small integer to them gives 2^52 + that integer


@njit(cache=True, nogil=True, error_model="numpy")
def _log_split(bits: NDArray[np.int64], mantissa_bits: NDArray[np.int64], exponent_bits: NDArray[np.int64]) -> None:
    """Integer lanes: x = 2^k·m with m in [√2/2, √2); writes m's bits and the bits of the double 2^52 + k + 1023
    (an exact int→float conversion that AVX2 lacks)."""
    for i in range(bits.shape[0]):
        b = bits[i] + _LOG_SHIFT
        biased = b >> 52
        exponent_bits[i] = _TWO_52 + biased
        mantissa_bits[i] = (b & _MANTISSA) + (_SQRT_HALF_HIGH << 32)


@njit(cache=True, nogil=True, fastmath={"contract"}, error_model="numpy")
def _log_reduced(mantissa: NDArray[np.float64], exponent: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """Float lanes: out = k·ln 2 + log m, from ``_log_split``'s halves."""
    c1, c2, c3, c4, c5, c6, c7 = _LOG_COEFFICIENTS
    for i in range(mantissa.shape[0]):
        f = mantissa[i] - 1.0
        k = exponent[i] - 4503599627371519.0  # 2^52 + 1023
        half_square = 0.5 * f * f
        s = f / (2.0 + f)
        z = s * s
        w = z * z
        r = z * (c1 + w * (c3 + w * (c5 + w * c7))) + w * (c2 + w * (c4 + w * c6))
        out[i] = s * (half_square + r) + k * _LN2_LO - half_square + f + k * _LN2_HI


@njit(cache=True, nogil=True)
def log_positive(values: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """out (n,) = log(values (n,)) for positive normal doubles (no zeros, subnormals, infinities or NaNs: the
    caller checks), within 1 ulp. ``out`` may be ``values``."""
    n = values.shape[0]
    mantissa = np.empty(n)
    exponent = np.empty(n)
    _log_split(values.view(np.int64), mantissa.view(np.int64), exponent.view(np.int64))
    _log_reduced(mantissa, exponent, out)


@njit(cache=True, nogil=True)
def gather_log(values: NDArray[np.float64], order: NDArray[np.int64], out: NDArray[np.float64]) -> None:
    """out[order[i]] = log(values[i]) for positive normal ``values`` (``log_positive``): undo the solver's
    permutation and take logs. ``values`` is overwritten with its logs."""
    log_positive(values, values)
    for i in range(values.shape[0]):
        out[order[i]] = values[i]


@njit(cache=True, nogil=True)
def unpermute_within(
    values: NDArray[np.float64], order: NDArray[np.int64], low: float, high: float, out: NDArray[np.float64]
) -> bool:
    """out[order[i]] = values[i] while every value lies in [low, high]; False (``out`` partly written) at the
    first that does not: undo the solver's permutation and check the linear range in one pass."""
    for i in range(values.shape[0]):
        v = values[i]
        if not (v >= low and v <= high):
            return False
        out[order[i]] = v
    return True
