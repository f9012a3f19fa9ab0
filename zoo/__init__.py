r"""aleatoric-zoo: datasets, model families and a torch-free runtime for error densities.

The data path reads as one line: recipe → shards → model → metrics → graphs → runtime. Importing
:mod:`zoo` loads nothing heavy, so :mod:`zoo.runtime` works where torch is not installed.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
