r"""A user's own orthophoto or map as the terrain: read, checked and cut into patches."""

__all__ = ["IMAGE_FORMATS", "cut_patches", "read_terrain_image"]

from pathlib import Path

import numpy as np

IMAGE_FORMATS = (".png", ".tif", ".tiff", ".npy")

# ITU-R BT.601 luma weights: colour to grey as a monochrome camera would roughly see it.
_LUMA = np.array([0.299, 0.587, 0.114])


def read_terrain_image(path: Path, min_size: int = 1) -> np.ndarray:
    r"""Reads a terrain image as float32 grey levels stretched to :math:`[0, 1]`.

    A PNG or TIFF file (read with Pillow) or a ``.npy`` array of shape :math:`(H, W)`,
    :math:`(H, W, 3)` or :math:`(H, W, 4)`; colour becomes grey by the BT.601 luma weights
    and an alpha channel is ignored.

    Arguments:
        path: The image file.
        min_size: The smallest height and width accepted, in pixels.

    Raises:
        ValueError: The file is missing, unreadable, of another format, smaller than
            ``min_size``, non-finite or constant.
    """
    suffix = path.suffix.lower()
    if suffix not in IMAGE_FORMATS:
        raise ValueError(
            f"terrain image {path}: unsupported format {suffix!r}; use .png, .tif or .npy"
        )
    try:
        if suffix == ".npy":
            array = np.load(path, allow_pickle=False)
        else:
            from PIL import Image

            with Image.open(path) as image:
                array = np.asarray(image)
    except OSError as error:
        reason = error.strerror or str(error)
        raise ValueError(f"cannot read terrain image {path}: {reason}") from None
    if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
        raise ValueError(f"terrain image {path} is not a real-valued image ({array.dtype})")
    if array.ndim == 3 and array.shape[2] in (3, 4):
        array = array[..., :3].astype(np.float64) @ _LUMA
    elif array.ndim == 3 and array.shape[2] in (1, 2):
        array = array[..., 0]
    if array.ndim != 2:
        raise ValueError(f"terrain image {path} must be (H, W) or (H, W, 3), got {array.shape}")
    array = array.astype(np.float64)
    if not np.isfinite(array).all():
        raise ValueError(f"terrain image {path} holds non-finite values")
    height, width = array.shape
    if min(height, width) < min_size:
        raise ValueError(
            f"terrain image {path} is {height}×{width} pixels, smaller than the "
            f"{min_size}×{min_size} map patch a search window needs"
        )
    low, high = array.min(), array.max()
    if high - low <= 1e-12 * max(abs(high), 1.0):
        raise ValueError(f"terrain image {path} is constant: it has nothing to match")
    return ((array - low) / (high - low)).astype(np.float32)


def cut_patches(rng: np.random.Generator, image: np.ndarray, n: int, size: int) -> np.ndarray:
    r"""Square patches of a terrain image at uniformly random places.

    Arguments:
        rng: The random generator.
        image: The terrain :math:`(H, W)`, at least ``size`` on each side.
        n: The number of patches.
        size: Their side in pixels.

    Returns:
        Patches :math:`(n, size, size)`, float32.
    """
    height, width = image.shape
    top = rng.integers(0, height - size + 1, n)
    left = rng.integers(0, width - size + 1, n)
    axis = np.arange(size)
    return image[(top[:, None] + axis)[:, :, None], (left[:, None] + axis)[:, None, :]]
