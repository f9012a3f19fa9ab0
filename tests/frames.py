"""Landmark frames whose residuals at the true camera position are held-out test residuals."""

import numpy as np
from export_cases import CASES

from zoo.data import Dataset
from zoo.runtime import DensityModel

TRUTH = np.array([300.0, 410.0])


def landmark_frame(built, case, landmarks=6, hypotheses=9, seed=0):
    r"""A case's model, and a frame of ``landmarks`` matches with ``hypotheses`` camera
    positions about the truth: (model, conditions, positions, matches, hypotheses)."""
    folders, exported = built
    model = DensityModel.load(exported[case].folder)
    test = Dataset.open(folders[CASES[case][0]]).split("test").load()
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(test["residual"]), landmarks, replace=False)
    positions = rng.uniform(0, 1000, (landmarks, 2))
    matches = positions - TRUTH - test["residual"][rows]
    particles = TRUTH + rng.normal(0, 0.5, (hypotheses, 2))
    return model, test["condition"][rows], positions, matches, particles
