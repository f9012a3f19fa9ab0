r"""The model families and the condition encoders they share.

| family id | class | paper section |
| --- | --- | --- |
| ``fixed-gaussian`` | :class:`~zoo.models.fixed_gaussian.FixedGaussian` | TRN benchmark |
| ``gaussian`` | :class:`~zoo.models.gaussian.Gaussian` | Parametric |
| ``gmm`` | :class:`~zoo.models.gmm.GaussianMixture` | Parametric GMM |
| ``discretized`` | :class:`~zoo.models.discretized.Discretized` | Discretized |
| ``flow`` | :class:`~zoo.models.flow.Flow` | Generative NF |
| ``sged-mixture`` | :class:`~zoo.models.sged_mixture.SGEDMixture` | (the simulator's MV-SGED) |
| ``ensemble`` | :class:`~zoo.models.ensemble.Ensemble` | (made by ``zoo ensemble``) |
"""

__all__ = ["COMBINED", "FAMILIES", "DataSpec", "DensityModel", "family_class"]

import importlib

from zoo.models.base import DataSpec, DensityModel

FAMILIES = {
    "fixed-gaussian": "zoo.models.fixed_gaussian:FixedGaussian",
    "gaussian": "zoo.models.gaussian:Gaussian",
    "gmm": "zoo.models.gmm:GaussianMixture",
    "discretized": "zoo.models.discretized:Discretized",
    "flow": "zoo.models.flow:Flow",
    "sged-mixture": "zoo.models.sged_mixture:SGEDMixture",
}
r"""The families ``zoo train`` fits to a dataset."""

COMBINED = {"ensemble": "zoo.models.ensemble:Ensemble"}
r"""The families made of trained runs (``zoo ensemble``), not trained themselves."""


def family_class(family: str) -> type[DensityModel]:
    r"""The class of a family id, imported on first use.

    Raises:
        ValueError: An unknown family id.
    """
    known = {**FAMILIES, **COMBINED}
    if family not in known:
        raise ValueError(f"unknown family {family!r}; families: {', '.join(FAMILIES)}")
    module, name = known[family].split(":")
    return getattr(importlib.import_module(module), name)
