r"""Special functions as plain tensor arithmetic, so that they export to ONNX.

ONNX has no ``Lgamma`` operator; :func:`log_gamma` is the shifted Stirling series instead,
built from ``Log``, ``Add``, ``Mul`` and ``Div`` only, and the torch models use it too, so that
training and the exported graphs compute the same normalising constants.

References:
    | Handbook of Mathematical Functions (Abramowitz & Stegun, 1964), 6.1.15 and 6.1.40
"""

__all__ = ["LOG_GAMMA_SHIFT", "log_gamma"]

import math

from torch import Tensor

LOG_GAMMA_SHIFT = 4
r"""The recurrence steps before the Stirling series: at :math:`z \geq 4` its first omitted
term, :math:`1 / (156 z^{13})`, is below :math:`10^{-10}`. Four steps and six terms take 17
operations where eight steps and four terms took 28: in an exported graph, where every
operation costs a dispatch at batch 1, fewer steps are the cheaper way to the same error."""

# The Stirling series' coefficients B_{2k} / (2k (2k - 1)) of z^{-(2k - 1)}, k = 1, ..., 6.
_STIRLING = (1 / 12, -1 / 360, 1 / 1260, -1 / 1680, 1 / 1188, -691 / 360360)
_HALF_LOG_TWO_PI = 0.5 * math.log(2 * math.pi)


def log_gamma(x: Tensor) -> Tensor:
    r"""The log-gamma function :math:`\log \Gamma(x)` for :math:`x > 0`.

    Shifts the argument by the recurrence :math:`\log \Gamma(x) = \log \Gamma(x + n) -
    \log \prod_{i < n} (x + i)` with :math:`n =` :data:`LOG_GAMMA_SHIFT`, then sums
    :math:`(z - \tfrac12) \log z - z + \tfrac12 \log 2\pi + \sum_k c_k z^{1 - 2k}` at
    :math:`z = x + n`. In float64 it agrees with :func:`scipy.special.gammaln` to
    :math:`10^{-10}` absolute from :math:`x = 10^{-4}` to :math:`10^4`, and to
    :math:`10^{-6}` relative beyond. In float32 its terms, about ten times the
    result, cancel to an error of a few :math:`10^{-6}`: a model evaluates it in float64 and
    rounds the result, which costs nothing, since it is taken once per component and
    condition.

    Arguments:
        x: Positive arguments, any shape.

    Returns:
        :math:`\log \Gamma(x)`, the shape and dtype of ``x``.
    """
    # One logarithm of the product: x < 10^75 keeps it finite in float64.
    product = x
    for step in range(1, LOG_GAMMA_SHIFT):
        product = product * (x + step)
    shift = product.log()
    z = x + LOG_GAMMA_SHIFT
    inverse = 1 / z
    square = inverse * inverse
    series = _STIRLING[-1]
    for coefficient in reversed(_STIRLING[:-1]):
        series = coefficient + square * series
    return (z - 0.5) * z.log() - z + _HALF_LOG_TWO_PI + inverse * series - shift
