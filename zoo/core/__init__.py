r"""What every layer shares, torch-free: files written whole, clean stops on signals and the
process pool that keeps them, one command per folder, the machine a measurement ran on, and a
training run's folder as files.

Nothing here imports another package of :mod:`zoo` but :mod:`zoo.errors`.
"""
