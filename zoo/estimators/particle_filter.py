r"""A bootstrap particle filter over a D-dimensional state, numpy only.

The filter holds particles :math:`x^{(i)}` with normalised log weights :math:`\log w^{(i)}`,
:math:`i = 1, \dots, N`. :meth:`ParticleFilter.predict` moves each particle through the
process model and :meth:`ParticleFilter.update` reweights by a measurement's likelihood, which
the caller gives as a function of the particles, so any error density (a learned non-Gaussian
one included) can drive the filter. Nothing here imports torch: the filter embeds next to
:mod:`zoo.runtime`.

References:
    | Novel approach to nonlinear/non-Gaussian Bayesian state estimation (Gordon et al., 1993)
    | https://doi.org/10.1049/ip-f-2.1993.0015

    | Improving Regularised Particle Filters (Musso et al., 2001)
    | https://doi.org/10.1007/978-1-4757-3437-9_12

    | A Tutorial on Particle Filtering and Smoothing: Fifteen years later (Doucet et al., 2009)
    | https://www.stats.ox.ac.uk/~doucet/doucet_johansen_tutorialPF2011.pdf
"""

__all__ = [
    "ParticleFilter",
    "UpdateReport",
    "effective_sample_size",
    "normalise_log_weights",
    "systematic_resample",
]

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

BISECTIONS = 20
r"""Bisection steps on a tempering exponent: they pin it to :math:`2^{-20}` of what remains."""


def normalise_log_weights(log_weights: np.ndarray) -> np.ndarray:
    r"""Normalises log weights by subtracting their log-sum-exp.

    Arguments:
        log_weights: Unnormalised log weights :math:`(N,)`; :math:`-\infty` is a zero weight.

    Returns:
        Log weights :math:`(N,)`, float64, whose exponentials sum to 1.

    Raises:
        ValueError: No log weight is finite, so every weight is zero, or one is NaN or
            :math:`+\infty`.
    """
    log_weights = np.asarray(log_weights, dtype=np.float64)
    if np.isnan(log_weights).any() or (log_weights == np.inf).any():
        raise ValueError("cannot normalise log weights that hold NaN or +inf")
    finite = np.isfinite(log_weights)
    if not finite.any():
        raise ValueError(f"cannot normalise {log_weights.size} log weights: none is finite")
    # The largest finite weight sets the scale, so exp never overflows and one term is exp(0).
    peak = log_weights[finite].max()
    return log_weights - (peak + np.log(np.exp(log_weights - peak).sum()))


def effective_sample_size(log_weights: np.ndarray) -> float:
    r"""The effective sample size :math:`1 / \sum_i w_i^2` of normalised weights.

    Arguments:
        log_weights: Log weights :math:`(N,)`, normalised or not.

    Returns:
        The effective sample size, in :math:`[1, N]`.

    Raises:
        ValueError: No log weight is finite, or one is NaN or :math:`+\infty`.
    """
    log_weights = normalise_log_weights(log_weights)
    # -log sum w^2 as a log-sum-exp of 2 log w, whose largest term is at most 1.
    twice = 2.0 * log_weights
    peak = twice.max()
    return float(np.exp(-(peak + np.log(np.exp(twice - peak).sum()))))


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    r"""Systematic resampling: one uniform draw places :math:`N` evenly spaced positions.

    The positions are :math:`(u + k) / N`, :math:`k = 0, \dots, N - 1`, with one
    :math:`u \sim \mathcal{U}[0, 1)`, and position :math:`k` picks the particle whose cumulative
    weight interval holds it. Particle :math:`i` is then picked :math:`\lfloor N w_i \rfloor` or
    :math:`\lceil N w_i \rceil` times, :math:`N w_i` on average, and never if :math:`w_i = 0`.

    Arguments:
        weights: Non-negative weights :math:`(N,)`; they are normalised here.
        rng: The generator that draws :math:`u`.

    Returns:
        The picked indices :math:`(N,)`, int64, in increasing order.

    Raises:
        ValueError: The weights are not a non-empty vector of finite non-negative numbers with
            a positive sum.
    """
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 1 or weights.size == 0:
        raise ValueError(f"resampling needs weights of shape (N,), not {weights.shape}")
    if not np.isfinite(weights).all() or (weights < 0).any() or weights.sum() <= 0:
        raise ValueError("resampling needs finite non-negative weights with a positive sum")
    n = weights.size
    cumulative = np.cumsum(weights)
    # x / x is exactly 1, so the last value and those of trailing zero weights are exactly 1:
    # no position (< 1) falls past the end or onto a zero-weight particle.
    cumulative /= cumulative[-1]
    cumulative[-1] = 1.0
    positions = (rng.random() + np.arange(n)) / n
    return np.searchsorted(cumulative, positions, side="right").astype(np.int64)


@dataclass(frozen=True)
class UpdateReport:
    r"""What one :meth:`ParticleFilter.update` did.

    Attributes:
        ess_before_resample: The effective sample size after the last stage's reweighting,
            before any resampling that followed it.
        resampled: Whether the particles were resampled (at any stage).
        stages: The number of tempering stages run, 1 for a plain Bayes update.
        likelihood_calls: The number of times the log likelihood was evaluated.
    """

    ess_before_resample: float
    resampled: bool
    stages: int
    likelihood_calls: int


@dataclass(eq=False)
class ParticleFilter:
    r"""Bootstrap particle filter over a D-dimensional state.

    Prediction draws each particle from the process model, here an additive step with
    Gaussian noise,

    .. math:: x_t^{(i)} = x_{t-1}^{(i)} + \delta_t + \omega^{(i)}, \quad
        \omega^{(i)} \sim \mathcal{N}(0, Q_t),

    and the update multiplies the weights by the measurement's likelihood,

    .. math:: \log w_t^{(i)} \leftarrow \log w_{t-1}^{(i)} + \log p(z_t \mid x_t^{(i)})
        - \log \sum_j w_{t-1}^{(j)} p(z_t \mid x_t^{(j)}).

    When the effective sample size :math:`1 / \sum_i (w^{(i)})^2` falls below
    :math:`\tau N`, the particles are resampled systematically and then roughened (Gordon et
    al., 1993): each dimension :math:`d` gets Gaussian jitter of standard deviation
    :math:`K E_d N^{-1/D}`, with :math:`E_d` the range of that dimension over the particles
    before resampling, so the copies of one particle spread out again.

    A sharp likelihood leaves few particles with weight. Progressive correction (Musso et al.,
    2001) splits the update into stages :math:`p(z \mid x) = \prod_s p(z \mid x)^{\beta_s}`,
    :math:`\sum_s \beta_s = 1`: each stage takes the largest :math:`\beta_s` that keeps the
    effective sample size at :math:`\tau N` or above, then resamples and roughens, so later
    stages weigh particles that have moved towards the likelihood's peak. The last stage takes
    whatever exponent remains.

    Everything random is drawn from :attr:`rng`: a seeded filter repeats bit for bit.

    Arguments:
        particles: The particles :math:`(N, D)`.
        log_weights: Their log weights :math:`(N,)`; they are normalised here.
        rng: The generator for process noise, resampling and roughening.
        resample_threshold: The fraction :math:`\tau \in (0, 1]`: resample when the effective
            sample size falls below :math:`\tau N`.
        roughening: The roughening constant :math:`K \geq 0`; 0 turns roughening off.
        max_stages: The most progressive-correction stages per update; 1 is a plain Bayes
            update.

    Example:
        >>> rng = np.random.default_rng(0)
        >>> pf = ParticleFilter.from_gaussian(np.zeros(2), np.eye(2), 1000, rng)
        >>> pf.predict(np.array([1.0, 0.0]), 0.1 * np.eye(2))
        >>> report = pf.update(lambda x: -0.5 * ((x - 1.0) ** 2).sum(axis=1) / 0.25)
        >>> pf.mean.shape, pf.covariance.shape
        ((2,), (2, 2))
    """

    particles: np.ndarray
    log_weights: np.ndarray
    rng: np.random.Generator
    resample_threshold: float = 0.5
    roughening: float = 0.2
    max_stages: int = 1

    def __post_init__(self) -> None:
        particles = np.array(self.particles, dtype=np.float64)
        if particles.ndim != 2 or particles.shape[0] < 1 or particles.shape[1] < 1:
            raise ValueError(f"particles must be of shape (N, D), not {particles.shape}")
        if not np.isfinite(particles).all():
            raise ValueError("particles must be finite")
        log_weights = np.array(self.log_weights, dtype=np.float64)
        if log_weights.shape != particles.shape[:1]:
            raise ValueError(
                f"log_weights must be of shape ({particles.shape[0]},), not {log_weights.shape}"
            )
        if np.isnan(log_weights).any() or (log_weights == np.inf).any():
            raise ValueError("log_weights must be finite or -inf")
        if not isinstance(self.rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, not {type(self.rng)}")
        if not 0.0 < self.resample_threshold <= 1.0:
            raise ValueError(
                f"resample_threshold must be in (0, 1], not {self.resample_threshold}"
            )
        if not (np.isfinite(self.roughening) and self.roughening >= 0.0):
            raise ValueError(f"roughening must be finite and non-negative, not {self.roughening}")
        if isinstance(self.max_stages, bool) or not isinstance(self.max_stages, int | np.integer):
            raise ValueError(f"max_stages must be an integer, not {self.max_stages!r}")
        if self.max_stages < 1:
            raise ValueError(f"max_stages must be at least 1, not {self.max_stages}")
        self.particles = particles
        self.log_weights = normalise_log_weights(log_weights)

    @classmethod
    def from_gaussian(
        cls,
        mean: np.ndarray,
        covariance: np.ndarray,
        n: int,
        rng: np.random.Generator,
        **options: float | int,
    ) -> "ParticleFilter":
        r"""Draws :math:`N` equally weighted particles from :math:`\mathcal{N}(\mu, \Sigma)`.

        Arguments:
            mean: The mean :math:`\mu`, :math:`(D,)`.
            covariance: The covariance :math:`\Sigma`, :math:`(D, D)`, positive semi-definite.
            n: The number of particles :math:`N`.
            rng: The generator, kept by the filter.
            options: ``resample_threshold``, ``roughening`` or ``max_stages``.

        Returns:
            The filter.

        Raises:
            ValueError: A shape is wrong, :math:`N < 1` or :math:`\Sigma` is not a covariance.
        """
        mean = np.asarray(mean, dtype=np.float64)
        if mean.ndim != 1 or mean.size < 1:
            raise ValueError(f"mean must be of shape (D,), not {mean.shape}")
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"the number of particles must be a positive integer, not {n!r}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, not {type(rng)}")
        factor = _factor(covariance, mean.size)
        particles = mean + rng.standard_normal((int(n), mean.size)) @ factor.T
        return cls(particles, np.full(int(n), -np.log(n)), rng, **options)

    @property
    def n(self) -> int:
        r"""The number of particles :math:`N`."""
        return self.particles.shape[0]

    @property
    def dim(self) -> int:
        r"""The state dimension :math:`D`."""
        return self.particles.shape[1]

    @property
    def weights(self) -> np.ndarray:
        r"""The normalised weights :math:`(N,)`."""
        return np.exp(self.log_weights)

    @property
    def mean(self) -> np.ndarray:
        r"""The weighted mean :math:`\sum_i w^{(i)} x^{(i)}`, :math:`(D,)`."""
        return self.weights @ self.particles

    @property
    def covariance(self) -> np.ndarray:
        r"""The weighted covariance :math:`\sum_i w^{(i)} (x^{(i)} - \bar{x})(x^{(i)} -
        \bar{x})^T`, :math:`(D, D)`."""
        centred = self.particles - self.mean
        return (self.weights[:, None] * centred).T @ centred

    @property
    def ess(self) -> float:
        r"""The effective sample size of the current weights."""
        return effective_sample_size(self.log_weights)

    def predict(self, delta: np.ndarray, covariance: np.ndarray) -> None:
        r"""Moves the particles by :math:`\delta` plus process noise :math:`\mathcal{N}(0, Q)`.

        Arguments:
            delta: The deterministic step :math:`\delta`, :math:`(D,)`.
            covariance: The process noise covariance :math:`Q`, :math:`(D, D)`, positive
                semi-definite; zero adds no noise.

        Raises:
            ValueError: A shape is wrong or :math:`Q` is not a covariance.
        """
        delta = np.asarray(delta, dtype=np.float64)
        if delta.shape != (self.dim,):
            raise ValueError(f"delta must be of shape ({self.dim},), not {delta.shape}")
        if not np.isfinite(delta).all():
            raise ValueError("delta must be finite")
        factor = _factor(covariance, self.dim)
        noise = self.rng.standard_normal(self.particles.shape) @ factor.T
        self.particles = self.particles + delta + noise

    def propose(
        self,
        mean: np.ndarray,
        covariance: np.ndarray,
        fraction: float,
        lost_density: float = 0.0,
    ) -> np.ndarray:
        r"""Draws a fraction of the particles from :math:`g = \mathcal{N}(m, S)` instead of the
        prior, such as about a per-frame fix, so that a likelihood far sharper than the prior's
        spread still finds particles on its peak.

        :math:`(1 - \phi) N` particles are resampled from the prior and :math:`\phi N` drawn
        from :math:`g`; together they are draws from the defensive mixture
        :math:`q = (1 - \phi) p + \phi g`, and each is weighted by :math:`\pi(x) / q(x)`,
        with the prior :math:`p` approximated by the Gaussian :math:`\hat p` of the weighted
        particles. The update that follows then targets :math:`\pi(x) p(z \mid x)`: a
        proposal centred on a false fix gets particles the prior gives no weight.

        A filter can lose track: after a stretch without texture its estimate may have
        drifted pixels from the truth while its covariance says tenths. With a lost-track
        density :math:`u > 0` the prior is :math:`\pi(x) = \hat p(x) + u`, the filter's
        belief plus a hypothesis, of prior probability :math:`\rho`, that the position is
        anywhere in an area :math:`A` about the prediction, :math:`u = \rho / A` (where
        :math:`\rho \ll 1` its share of :math:`\hat p` is left out). The update then moves the
        filter to a fix far from its belief when the likelihood's mass about the fix, times
        :math:`u`, outweighs its mean over the belief: for a likelihood peak of area
        :math:`a` (px²), when the peak is :math:`\log(1 / (u a))` nats above what the belief
        explains (Thrun et al.'s mixture proposal with a uniform alternative); with
        :math:`u = 0`, :math:`\pi = \hat p`.

        References:
            | Robust Monte Carlo localization for mobile robots (Thrun et al., 2001)
            | Weighted average importance sampling and defensive mixture distributions
            | (Hesterberg, 1995)

        Arguments:
            mean: The proposal's mean :math:`m`, :math:`(D,)`.
            covariance: Its covariance :math:`S`, :math:`(D, D)`, positive definite.
            fraction: The fraction :math:`\phi \in [0, 1)` of particles drawn from it.
            lost_density: The lost-track density :math:`u \geq 0` where the proposal is.

        Returns:
            Each particle's share of its prior density that is the lost-track hypothesis's,
            :math:`u / \pi(x)` :math:`(N,)`: weighted by the posterior, the probability that
            the filter had lost track. Zeros where nothing was drawn or :math:`u = 0`.

        Raises:
            ValueError: A shape is wrong, :math:`S` is not a covariance, :math:`\phi` is
                outside :math:`[0, 1)` or :math:`u` is negative or not finite.
        """
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"the proposal fraction must be in [0, 1), not {fraction}")
        if not (np.isfinite(lost_density) and lost_density >= 0.0):
            raise ValueError(f"the lost-track density must be finite and ≥ 0, not {lost_density}")
        mean = np.asarray(mean, dtype=np.float64)
        if mean.shape != (self.dim,) or not np.isfinite(mean).all():
            raise ValueError(f"the proposal mean must be finite of shape ({self.dim},)")
        factor = _factor(covariance, self.dim)
        drawn = round(fraction * self.n)
        if drawn == 0:
            return np.zeros(self.n)
        prior_mean, prior_covariance = self.mean, self.covariance
        indices = systematic_resample(self.weights, self.rng)
        kept = self.particles[indices[self.rng.permutation(self.n)[: self.n - drawn]]]
        fresh = mean + self.rng.standard_normal((drawn, self.dim)) @ factor.T
        self.particles = np.concatenate([kept, fresh])
        belief = _gaussian_log_pdf(self.particles, prior_mean, prior_covariance)
        lost = np.log(lost_density) if lost_density > 0 else -np.inf
        prior = np.logaddexp(belief, lost)
        proposal = np.logaddexp(
            np.log1p(-fraction) + belief,
            np.log(fraction) + _gaussian_log_pdf(self.particles, mean, factor @ factor.T),
        )
        self.log_weights = normalise_log_weights(prior - proposal)
        return np.exp(lost - prior)

    def update(self, log_likelihood: Callable[[np.ndarray], np.ndarray]) -> UpdateReport:
        r"""Reweights the particles by a measurement's likelihood, resampling if needed.

        Arguments:
            log_likelihood: A function from particles :math:`(N, D)` to their log
                likelihoods :math:`\log p(z \mid x)`, :math:`(N,)`; :math:`-\infty` marks an
                impossible particle.

        Returns:
            What the update did.

        Raises:
            ValueError: The log likelihood is of the wrong shape, holds NaN or :math:`+\infty`,
                or every particle has zero weight after it.
        """
        target = self.resample_threshold * self.n
        remaining, calls, resampled = 1.0, 0, False
        while True:
            ll = self._evaluate(log_likelihood)
            calls += 1
            rest = self.log_weights + remaining * ll
            if not np.isfinite(rest).any():
                raise ValueError(
                    "every particle has zero likelihood: the measurement rules out the whole "
                    "particle cloud"
                )
            if calls == self.max_stages or effective_sample_size(rest) >= target:
                beta = remaining
            else:
                beta = self._largest_exponent(ll, remaining, target)
            self.log_weights = normalise_log_weights(self.log_weights + beta * ll)
            # The last stage takes exactly what remains, so the exponents sum to 1.
            remaining = 0.0 if beta == remaining else remaining - beta
            ess = self.ess
            if remaining == 0.0 and ess >= target:
                break
            self._resample()
            resampled = True
            if remaining == 0.0:
                break
        return UpdateReport(
            ess_before_resample=ess, resampled=resampled, stages=calls, likelihood_calls=calls
        )

    def _evaluate(self, log_likelihood: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        r"""Calls the log likelihood on the particles and checks what it returns."""
        ll = np.asarray(log_likelihood(self.particles), dtype=np.float64)
        if ll.shape != (self.n,):
            raise ValueError(f"the log likelihood must return shape ({self.n},), not {ll.shape}")
        if np.isnan(ll).any():
            raise ValueError(f"the log likelihood is NaN for {np.isnan(ll).sum()} particles")
        if (ll == np.inf).any():
            raise ValueError(f"the log likelihood is +inf for {(ll == np.inf).sum()} particles")
        return ll

    def _largest_exponent(self, ll: np.ndarray, remaining: float, target: float) -> float:
        r"""Bisects for the largest exponent in :math:`(0, r]` that keeps the effective sample
        size of :math:`\log w + \beta \ell` at the target or above.

        With equal weights (as after a resample) the effective sample size falls
        monotonically with :math:`\beta`, so bisection finds the boundary. If even the
        smallest tried exponent falls short (weights that were already degenerate), that
        smallest one is taken, so the stage still progresses.
        """
        low, high = 0.0, remaining
        for _ in range(BISECTIONS):
            middle = 0.5 * (low + high)
            if effective_sample_size(self.log_weights + middle * ll) >= target:
                low = middle
            else:
                high = middle
        return low if low > 0.0 else high

    def _resample(self) -> None:
        r"""Resamples systematically to equal weights, then roughens."""
        # The spread is measured before resampling, which collapses it onto a few particles.
        spread = self.particles.max(axis=0) - self.particles.min(axis=0)
        indices = systematic_resample(self.weights, self.rng)
        self.particles = self.particles[indices]
        self.log_weights = np.full(self.n, -np.log(self.n))
        if self.roughening > 0.0:
            scale = self.roughening * spread * self.n ** (-1.0 / self.dim)
            self.particles = self.particles + scale * self.rng.standard_normal(
                self.particles.shape
            )


def _gaussian_log_pdf(x: np.ndarray, mean: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    r""":math:`\log \mathcal{N}(x; \mu, \Sigma)` of points :math:`(N, D)`.

    Raises:
        ValueError: :math:`\Sigma` is singular, as for particles that all coincide.
    """
    sign, log_det = np.linalg.slogdet(covariance)
    if sign <= 0:
        raise ValueError("the particles' covariance is singular: they have collapsed")
    centred = x - mean
    mahalanobis = np.einsum("ni,ij,nj->n", centred, np.linalg.inv(covariance), centred)
    return -0.5 * (mahalanobis + log_det + x.shape[1] * np.log(2 * np.pi))


def _factor(covariance: np.ndarray, dim: int) -> np.ndarray:
    r"""A factor :math:`F` with :math:`F F^T = \Sigma` of a positive semi-definite covariance.

    An eigendecomposition rather than a Cholesky factor, so singular covariances (no noise
    along some direction) are allowed.

    Raises:
        ValueError: The covariance is not :math:`(D, D)`, finite, symmetric and positive
            semi-definite.
    """
    covariance = np.asarray(covariance, dtype=np.float64)
    if covariance.shape != (dim, dim):
        raise ValueError(f"covariance must be of shape ({dim}, {dim}), not {covariance.shape}")
    if not np.isfinite(covariance).all():
        raise ValueError("covariance must be finite")
    scale = np.abs(covariance).max()
    if not np.allclose(covariance, covariance.T, rtol=0.0, atol=1e-12 * scale):
        raise ValueError("covariance must be symmetric")
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    if eigenvalues.min() < -1e-10 * scale:
        raise ValueError(
            f"covariance must be positive semi-definite: eigenvalue {eigenvalues.min():.3g}"
        )
    return eigenvectors * np.sqrt(np.clip(eigenvalues, 0.0, None))
