r"""Training and scoring run folders (torch): ``zoo train``, its input pipelines (rows in memory
or streamed from the shards), checkpoints, ``zoo ensemble`` and ``zoo eval``.

:mod:`zoo.training.train` fits a family of :mod:`zoo.models` to a dataset of :mod:`zoo.data`
and writes a run folder (:mod:`zoo.core.run_folder`); :mod:`zoo.training.evaluate` scores it
against the true density with :mod:`zoo.metrics`; :mod:`zoo.training.ensemble` combines
finished runs into one.
"""
