r"""A simulated TRN flight: a map, a path, drifting odometry and closed-loop landmark matches.

A nadir camera flies a smooth path over one large map
(:class:`~zoo.trn.terrain_map.TerrainMap`) at 1 map pixel per image pixel, so a map point
:math:`m` seen from camera position :math:`p` (row, column) is at camera coordinates
:math:`u = m - p`. Each frame, the landmarks of a database in view of the camera at its true
position are matched in search windows placed where the estimator predicts them: at
:math:`m_l - \hat p` for the predicted position :math:`\hat p`. A landmark truly appears at
:math:`m_l - p`, so its true offset from the window centre is :math:`\tau = \hat p - p`, the
same for all of the frame's landmarks; a bad prediction moves every landmark towards the
window's edge or out of it, where matching fails (closed loop).

The matching itself is the ``trn-surface`` source's, :func:`zoo.trn.match_landmarks`: the same
camera effects, NCC, re-centring and classes on patches cut from the map instead of rendered
per row, so a model trained on those surfaces sees the same kind of condition in flight.

The attitude and altitude errors left after the INS has rectified the image are a rotation
and scale error drawn per frame and shared by its landmarks; as in the ``trn-surface`` source,
each window is rotated and scaled about its own landmark, so they distort the windows but do
not move the landmarks.

Every draw comes from a child of ``numpy.random.SeedSequence(recipe.seed)``: one each for the
map, the trajectory, the landmark database, the odometry and the start, and one per frame for
the choice of landmarks and the camera (common random numbers: :meth:`Flight.observe` is a pure
function of the recipe, the frame and the prediction, and two estimators whose predictions
coincide see identical observations).
"""

__all__ = ["Flight", "Observation", "scene_growth"]

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from zoo.core.machine import available_memory
from zoo.errors import InputError

from .config import TRNConfig
from .flight_recipe import FlightRecipe
from .matching import CLASSES
from .source import match_landmarks
from .terrain_map import TerrainMap, crop, texture

# Waypoints of the closed path, and the spline samples per waypoint its length is measured on.
_WAYPOINTS = 7
_SAMPLES = 2048


@dataclass(frozen=True)
class Observation:
    r"""One frame's landmark matches.

    For a hypothesis :math:`h` of the camera position the residuals are
    :math:`(m_l - h) - \hat u_l` (:meth:`residuals`); at the true position they are
    ``truth_residual``, the residuals the matcher reports, up to float rounding.

    Arguments:
        conditions: Similarity surfaces re-centred on their peaks :math:`(L, C, C)`, float32.
        landmarks: Map positions :math:`m_l` of the matched landmarks :math:`(L, 2)`, float64.
        matches: Matched image locations :math:`\hat u_l` in camera coordinates
            :math:`(L, 2)`: the window centre :math:`m_l - \hat p` plus the matched offset
            from it, float64.
        match_class: Indices into :data:`zoo.trn.CLASSES` :math:`(L,)`, int8.
        terrain: Indices into the flight's ``terrain_names`` :math:`(L,)`, int8.
        truth_residual: True minus matched location :math:`(L, 2)` in pixels, float32.
    """

    conditions: np.ndarray
    landmarks: np.ndarray
    matches: np.ndarray
    match_class: np.ndarray
    terrain: np.ndarray
    truth_residual: np.ndarray

    @classmethod
    def empty(cls, size: int) -> "Observation":
        r"""A frame without landmarks in view, with conditions of side ``size``."""
        conditions = np.zeros((0, size, size), np.float32)
        labels = np.zeros(0, dtype=np.int8)
        return cls(
            conditions,
            np.zeros((0, 2)),
            np.zeros((0, 2)),
            labels,
            labels.copy(),
            np.zeros((0, 2), np.float32),
        )

    def residuals(self, positions: np.ndarray) -> np.ndarray:
        r"""The residuals of every landmark under each hypothesis of the camera position.

        Arguments:
            positions: Hypotheses :math:`h` :math:`(N, 2)`.

        Returns:
            :math:`(m_l - h) - \hat u_l` :math:`(N, L, 2)`, float64.
        """
        positions = np.asarray(positions, dtype=np.float64)
        return (self.landmarks[None] - positions[:, None]) - self.matches[None]


class Flight:
    r"""A simulated TRN flight, built from a recipe.

    Attributes:
        recipe: The recipe.
        config: The matcher's settings (``recipe.camera.matcher``).
        map: The map.
        truth: True camera positions per frame :math:`(F, 2)` in map pixels (row, column).
        odometry: Measured displacement from each frame to the next :math:`(F - 1, 2)`: the
            true one plus a random-walk bias and white noise.
        start: The estimator's initial position estimate :math:`(2,)`, the truth plus
            Gaussian noise of ``start_std`` per axis.
        start_std: Standard deviation of ``start``'s error per axis, in pixels.
        landmarks: The landmark database :math:`(M, 2)`, map positions of the centres of the
            most textured templates.
        landmark_terrain: Terrain index of each landmark :math:`(M,)`, int8.
        terrain_names: Names of the terrain indices.
        class_names: Names of the match classes, :data:`zoo.trn.CLASSES`.
    """

    class_names: tuple[str, ...] = CLASSES

    def __init__(
        self,
        recipe: FlightRecipe,
        map: TerrainMap,
        truth: np.ndarray,
        odometry: np.ndarray,
        start: np.ndarray,
        landmarks: np.ndarray,
        frames: np.random.SeedSequence,
    ) -> None:
        self.recipe = recipe
        self.config = recipe.camera.matcher
        self.map = map
        self.truth = truth
        self.odometry = odometry
        self.start = start
        self.start_std = recipe.start.std
        self.landmarks = landmarks
        self.landmark_terrain = map.label(landmarks)
        self.terrain_names = map.terrain_names
        self._frames = frames

    @classmethod
    def from_recipe(cls, recipe: FlightRecipe) -> "Flight":
        r"""Builds the map, the path, the odometry, the start and the landmark database.

        The path is a closed periodic cubic spline through random waypoints about the map
        centre, fitted into the part of the map where the whole footprint and the matching
        patches of every landmark in view stay inside the map, and flown at constant ground
        speed from a random point in a random direction, round again if the flight is longer
        than one lap.

        Raises:
            InputError: The recipe's map image cannot be read or is too small, or its
                procedural map would need more memory than is available
                (:meth:`TerrainMap.procedural_bytes`), refused before anything is allocated.
        """
        streams = np.random.SeedSequence(recipe.seed).spawn(6)
        rng = [np.random.default_rng(stream) for stream in streams[:5]]
        settings, camera = recipe.map, recipe.camera
        config = camera.matcher
        if settings.image is not None:
            terrain = TerrainMap.from_image(settings.image, recipe.min_map_size)
        else:
            _check_memory(settings.size, settings.tile)
            terrain = TerrainMap.procedural(rng[0], settings.size, settings.tile, settings.terrain)

        P, W = config.patch_size, config.window_size
        margin = math.ceil((camera.footprint - W) / 2 + (P - 1) / 2)
        high = np.array(terrain.shape, dtype=np.float64) - 1 - margin
        truth = _path(rng[1], recipe.frames, camera.step, np.full(2, float(margin)), high)
        landmarks = _database(rng[2], terrain, recipe)

        measured = _odometry(rng[3], truth, recipe)
        start = truth[0] + rng[4].normal(0, recipe.start.std, 2)
        return cls(recipe, terrain, truth, measured, start, landmarks, streams[5])

    @property
    def dead_reckoning(self) -> np.ndarray:
        r"""Positions :math:`(F, 2)` from the start and the odometry alone."""
        return self.start + np.concatenate([np.zeros((1, 2)), np.cumsum(self.odometry, axis=0)])

    def frame_rng(self, frame: int) -> np.random.Generator:
        r"""A fresh generator of a frame's own stream: child ``frame`` of the frames' seed
        sequence, as ``spawn`` would make it, whatever was drawn before."""
        stream = self._frames
        key = (*stream.spawn_key, frame)
        return np.random.default_rng(
            np.random.SeedSequence(stream.entropy, spawn_key=key, pool_size=stream.pool_size)
        )

    def observe(
        self, frame: int, predicted: np.ndarray, condition_size: int | None = None
    ) -> Observation:
        r"""Matches the landmarks in view at a frame, in windows about their predicted places.

        The landmarks in view are those whose search window lies wholly in the camera image at
        the true position; up to ``recipe.landmarks.per_frame`` of them are chosen at random.
        The frame's rotation and scale error, the choice and the camera effects come from the
        frame's own stream, so they do not depend on ``predicted``.

        When the true offset :math:`\tau` exceeds ``config.max_offset``, the scene patch grows
        to hold the offset window: the camera sees the right part of the scene, where the
        landmark is outside the template's reach or near the edge, and the match is false.
        Scene pixels beyond the map's border repeat it.

        The side of the re-centred conditions is the model's, not the flight's: the crop
        about the peak draws nothing, so the matches, residuals and classes are the same
        whatever the side, and models of other condition sizes fly the same matches.

        Arguments:
            frame: The frame index in :math:`[0, F)`.
            predicted: The estimator's predicted camera position :math:`\hat p` :math:`(2,)`.
            condition_size: The odd side of the conditions; by default the matcher's
                (``config.condition_size``).

        Returns:
            The frame's matches.

        Raises:
            IndexError: No such frame.
            ValueError: ``predicted`` is not two finite numbers.
        """
        if not 0 <= frame < len(self.truth):
            raise IndexError(f"frame {frame} is not in [0, {len(self.truth)})")
        predicted = np.asarray(predicted, dtype=np.float64)
        if predicted.shape != (2,) or not np.isfinite(predicted).all():
            raise ValueError(f"predicted must be two finite numbers, got {predicted!r}")
        config, camera = self.config, self.recipe.camera
        if condition_size is not None and condition_size != config.condition_size:
            config = dataclasses.replace(config, crop=condition_size)
        T, W, P = config.template_size, config.window_size, config.patch_size
        rng = self.frame_rng(frame)
        truth = self.truth[frame]
        reach = (camera.footprint - W) / 2
        visible = np.flatnonzero((np.abs(self.landmarks - truth) <= reach).all(axis=1))
        chosen = np.sort(rng.permutation(visible)[: self.recipe.landmarks.per_frame])
        angle = np.radians(rng.uniform(-config.rotation, config.rotation))
        scale = 1 + rng.uniform(-config.scale, config.scale)
        n = len(chosen)
        if n == 0:
            return Observation.empty(config.condition_size)

        points = self.landmarks[chosen]
        offset = np.tile(predicted - truth, (n, 1))
        grow = scene_growth(config, offset)
        reference = crop(self.map.reference, points, P)
        scene = crop(self.map.scene, points, P + 2 * grow)
        match = match_landmarks(
            rng, reference, scene, offset, np.full(n, angle), np.full(n, scale), config
        )
        matches = (points - predicted) + (match.match - (W - T) / 2)
        terrain = self.landmark_terrain[chosen]
        return Observation(
            match.condition, points, matches, match.match_class, terrain, match.residual
        )


def scene_growth(config: TRNConfig, offset: np.ndarray) -> int:
    r"""The pixels a scene patch of side ``config.patch_size`` grows by on each side to hold
    the windows of true offsets beyond ``config.max_offset``.

    Arguments:
        config: The matcher.
        offset: The true offsets :math:`(n, 2)` of the patches, in pixels.
    """
    # The patch holds the window for offsets up to max_offset; each pixel of offset beyond
    # it reaches (1 + scale)(cos + sin) pixels farther into the rotated, scaled scene.
    excess = max(0.0, float(np.abs(offset).max(initial=0.0)) - config.max_offset)
    theta = math.radians(config.rotation)
    return math.ceil(excess * (1 + config.scale) * (math.cos(theta) + math.sin(theta)))


def _check_memory(size: int, tile: int) -> None:
    r"""Refuses a procedural map whose arrays would not fit in the available memory, where the
    available memory can be read."""
    needed, available = TerrainMap.procedural_bytes(size, tile), available_memory()
    if available is not None and needed > available:
        raise InputError(
            f"[map] size {size} needs about {needed / 2**30:,.1f} GiB for its arrays, more "
            f"than the {available / 2**30:,.1f} GiB available"
        )


def _path(
    rng: np.random.Generator, frames: int, step: float, low: np.ndarray, high: np.ndarray
) -> np.ndarray:
    r"""Positions :math:`(frames, 2)` a constant ``step`` apart along a smooth closed path in
    the box :math:`[low, high]`."""
    centre, half = (low + high) / 2, (high - low) / 2
    # Waypoints in turn about the centre, so the loop hardly ever crosses itself.
    angle = (np.arange(_WAYPOINTS) + rng.uniform(-0.3, 0.3, _WAYPOINTS)) * (2 * np.pi / _WAYPOINTS)
    radius = rng.uniform(0.35, 1.0, (_WAYPOINTS, 1))
    points = centre + radius * half * np.stack([np.sin(angle), np.cos(angle)], axis=1)
    loop = CubicSpline(
        np.arange(_WAYPOINTS + 1), np.vstack([points, points[:1]]), bc_type="periodic"
    )
    dense = loop(np.linspace(0, _WAYPOINTS, _WAYPOINTS * _SAMPLES + 1))
    if rng.random() < 0.5:
        dense = dense[::-1]
    # A spline can overshoot its waypoints: shrink the loop about the centre into the box.
    spread = np.abs(dense - centre).max(axis=0)
    dense = centre + (dense - centre) * np.minimum(1, half / np.maximum(spread, 1e-12))
    length = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
    along = (rng.uniform(0, length[-1]) + step * np.arange(frames)) % length[-1]
    return np.stack([np.interp(along, length, dense[:, k]) for k in (0, 1)], axis=1)


def _odometry(rng: np.random.Generator, truth: np.ndarray, recipe: FlightRecipe) -> np.ndarray:
    r"""Measured displacements :math:`(F - 1, 2)`: true ones plus a random-walk bias and noise."""
    settings = recipe.odometry
    steps = len(truth) - 1
    initial = rng.normal(0, settings.bias, 2)
    walk = rng.normal(0, settings.bias_walk, (steps, 2))
    walk[:1] = 0  # the first displacement has the initial bias itself
    bias = initial + np.cumsum(walk, axis=0)
    return np.diff(truth, axis=0) + bias + rng.normal(0, settings.noise, (steps, 2))


def _database(rng: np.random.Generator, terrain: TerrainMap, recipe: FlightRecipe) -> np.ndarray:
    r"""The landmark database: the most textured of the candidate templates on a jittered grid,
    as map positions :math:`(M, 2)` of their centres, in grid order."""
    settings, config = recipe.landmarks, recipe.camera.matcher
    T, P = config.template_size, config.patch_size
    # Template corners t whose P-patch, centred on t + (T - 1) / 2, lies inside the map.
    first, spacing = (P - T) // 2, settings.spacing
    axes = []
    for extent in terrain.shape:
        last = extent - (P + T) // 2
        axes.append(
            first + (last - first) % spacing // 2 + np.arange(0, last - first + 1, spacing)
        )
    corner = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
    jitter = spacing // 4
    corner = corner + rng.integers(-jitter, jitter + 1, corner.shape)
    corner = np.clip(corner, first, np.array(terrain.shape) - (P + T) // 2)
    centres = corner + (T - 1) / 2
    score = texture(terrain.reference, centres, T)
    keep = math.ceil(settings.keep * len(score))
    kept = np.zeros(len(score), dtype=bool)
    kept[np.argsort(-score, kind="stable")[:keep]] = True
    kept &= score >= settings.min_texture
    return centres[kept]
