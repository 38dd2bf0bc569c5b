"""Image processor for (Stream)VGGT: the official VGGT preprocessing as a transformers 5.x PIL-backend processor.

It reproduces `load_and_preprocess_images` of facebookresearch/vggt (`vggt/utils/load_fn.py` @ 44b3afb) bit for bit:

- RGBA images are alpha-composited onto opaque white, then every image is converted to RGB (grayscale ``L`` and
  palette ``P`` become three channels; other alpha-carrying modes lose their alpha, as in the reference);
- ``mode="crop"``: width ``target_size``, height ``round(h * (target_size / w) / patch_size) * patch_size`` (Python
  rounding), PIL bicubic, then the rows are centre-cropped to ``target_size`` when taller;
- ``mode="pad"``: the longer side becomes ``target_size``, the other is rounded to a multiple of ``patch_size``,
  PIL bicubic, then centre padding with white to ``target_size x target_size`` (top/left get ``pad // 2``);
- when one call yields frames of different sizes (crop mode with mixed aspect ratios), every frame is centre-padded
  with white to the largest height and width, with a warning, so that one call (one video) keeps one size;
- output ``pixel_values`` in ``[0, 1]`` (``uint8 / 255``), **without** mean/std normalisation: the model normalises
  internally.

Shape symbols: ``N`` images in one call, ``H, W`` the output frame size.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from PIL import Image
from transformers.image_processing_backends import PilBackend
from transformers.image_processing_base import BatchFeature
from transformers.image_utils import ChannelDimension, PILImageResampling, infer_channel_dimension_format
from transformers.processing_utils import ImagesKwargs, Unpack
from transformers.utils import TensorType, logging

from .input_checks import check_unit_range, integer_full_scale

logger = logging.get_logger(__name__)

PREPROCESSING_MODES = ("crop", "pad")

# 8-bit white; padding happens on uint8 frames so that it is exactly 1.0 after the rescale.
_WHITE = 255


class StreamVGGTImageProcessorKwargs(ImagesKwargs, total=False):
    """Keyword arguments specific to [`StreamVGGTImageProcessor`].

    Attributes:
        mode (`str`, *optional*, defaults to `"crop"`):
            `"crop"` (width = `target_size`, centre-crop taller frames) or `"pad"` (longer side = `target_size`,
            white padding to a square).
        target_size (`int`, *optional*, defaults to 518):
            Frame width (crop) or square side (pad) in pixels; the model's `img_size`. A multiple of `patch_size`.
        patch_size (`int`, *optional*, defaults to 14):
            The resized side that is not `target_size` is rounded to a multiple of this; the model's `patch_size`.
    """

    mode: str | None
    target_size: int | None
    patch_size: int | None


class StreamVGGTImageProcessor(PilBackend):
    r"""
    Constructs a StreamVGGT image processor reproducing the official VGGT preprocessing (`crop` or `pad` mode).

    Inputs may be PIL images (any mode), local file paths (opened with PIL without EXIF rotation, as the reference
    does), or NumPy arrays / torch tensors of shape `[H, W]`, `[H, W, C]` or `[C, H, W]` with `C` in `{1, 3, 4}`
    (`uint8`, `uint16`, or floats in `[0, 1]`; the rule of `input_checks`, other integer types are rejected). 16-bit
    and float images (`uint16` arrays, PIL modes `I;16*`, `I` and `F`) are scaled by their real range and then
    quantised to `uint8`, because the reference resizes 8-bit PIL images. A 4-D array or a (nested) list is a batch.

    Args:
        mode (`str`, *optional*, defaults to `"crop"`):
            `"crop"` or `"pad"`, see the module docstring.
        target_size (`int`, *optional*, defaults to 518):
            The model's `img_size`.
        patch_size (`int`, *optional*, defaults to 14):
            The model's `patch_size`.
        resample (`PILImageResampling`, *optional*, defaults to `PILImageResampling.BICUBIC`):
            PIL resampling filter; the reference uses bicubic.
        do_rescale (`bool`, *optional*, defaults to `True`):
            Whether to map `uint8` values to `[0, 1]` (division by `1 / rescale_factor`).
        do_normalize (`bool`, *optional*, defaults to `False`):
            Kept `False` for VGGT: the model applies the ImageNet normalisation itself.

    Example:

    ```python
    >>> processor = StreamVGGTImageProcessor(mode="crop")
    >>> processor(images=[frame_a, frame_b], return_tensors="pt")["pixel_values"].shape  # 640x480 frames
    torch.Size([2, 3, 392, 518])
    ```
    """

    valid_kwargs = StreamVGGTImageProcessorKwargs
    model_input_names = ["pixel_values"]

    mode = "crop"
    target_size = 518
    patch_size = 14
    resample = PILImageResampling.BICUBIC
    do_convert_rgb = True
    do_rescale = True
    rescale_factor = 1 / 255
    do_normalize = False

    def __init__(self, **kwargs: Unpack[StreamVGGTImageProcessorKwargs]) -> None:
        super().__init__(**kwargs)
        self._check_geometry(self.mode, self.target_size, self.patch_size)

    @classmethod
    def from_model_config(
        cls, config: Any, **kwargs: Unpack[StreamVGGTImageProcessorKwargs]
    ) -> StreamVGGTImageProcessor:
        """Build a processor matching a model config (reads its `img_size` and `patch_size`).

        Parameters
        ----------
        config : object
            Any object with integer attributes `img_size` and `patch_size` (e.g. a `StreamVGGTConfig`).
        **kwargs
            Other processor options (`mode`, ...); explicit `target_size` / `patch_size` win over the config.
        """
        kwargs.setdefault("target_size", config.img_size)
        kwargs.setdefault("patch_size", config.patch_size)
        return cls(**kwargs)

    # ------------------------------------------------------------------ geometry

    @staticmethod
    def _check_geometry(mode: str, target_size: int, patch_size: int) -> None:
        if mode not in PREPROCESSING_MODES:
            raise ValueError(f"`mode` must be one of {PREPROCESSING_MODES}, got {mode!r}.")
        if not isinstance(patch_size, int) or isinstance(patch_size, bool) or patch_size < 1:
            raise ValueError(f"`patch_size` must be a positive integer, got {patch_size!r}.")
        if not isinstance(target_size, int) or isinstance(target_size, bool) or target_size < patch_size:
            raise ValueError(f"`target_size` must be an integer >= patch_size ({patch_size}), got {target_size!r}.")
        if target_size % patch_size != 0:
            raise ValueError(
                f"`target_size` must be a multiple of `patch_size` so that frames tile into patches; got "
                f"target_size={target_size}, patch_size={patch_size} (VGGT uses 518 = 37 * 14)."
            )

    def get_resized_size(
        self,
        height: int,
        width: int,
        mode: str | None = None,
        target_size: int | None = None,
        patch_size: int | None = None,
    ) -> tuple[int, int]:
        """Size `(height, width)` an image of `(height, width)` is bicubically resized to, before crop/pad.

        The arithmetic is the reference's, operation for operation, so that ties round identically:
        `round(height * (target_size / width) / patch_size) * patch_size` with Python's `round`.
        """
        mode = self.mode if mode is None else mode
        target_size = self.target_size if target_size is None else target_size
        patch_size = self.patch_size if patch_size is None else patch_size
        self._check_geometry(mode, target_size, patch_size)
        if mode == "pad" and height > width:
            new_height = target_size
            new_width = round(width * (new_height / height) / patch_size) * patch_size
        else:
            new_width = target_size
            new_height = round(height * (new_width / width) / patch_size) * patch_size
        if new_height < 1 or new_width < 1:
            raise ValueError(
                f"An image of {width}x{height} (WxH) is too elongated for mode={mode!r}: its short side would round "
                f"to 0 patches of {patch_size} pixels at target_size={target_size}."
            )
        return new_height, new_width

    def get_output_size(
        self,
        height: int,
        width: int,
        mode: str | None = None,
        target_size: int | None = None,
        patch_size: int | None = None,
    ) -> tuple[int, int]:
        """Final `(H, W)` of one preprocessed image of `(height, width)` (after the crop or the padding).

        Useful to check, before streaming, that every frame of a video will get the same size.
        """
        mode = self.mode if mode is None else mode
        target_size = self.target_size if target_size is None else target_size
        new_height, new_width = self.get_resized_size(height, width, mode, target_size, patch_size)
        if mode == "pad":
            return target_size, target_size
        return min(new_height, target_size), new_width

    # ------------------------------------------------------------------ inputs

    def fetch_images(self, image_url_or_urls: Any) -> Any:
        """Open local image paths with PIL, leaving everything else untouched.

        transformers' default `load_image` applies EXIF rotation and converts to RGB, which would drop the alpha
        channel before the white compositing; the reference opens files with a bare `Image.open`, so do we.
        URLs and base64 strings are rejected: this package never downloads anything.
        """
        if isinstance(image_url_or_urls, (list, tuple)):
            return [self.fetch_images(item) for item in image_url_or_urls]
        if isinstance(image_url_or_urls, (str, os.PathLike)):
            path = os.fspath(image_url_or_urls)
            if not os.path.isfile(path):
                raise ValueError(
                    f"Image path {path!r} is not an existing file; pass local paths, PIL images, NumPy arrays or "
                    "torch tensors (URLs are not downloaded)."
                )
            with Image.open(path) as image:
                image.load()
            return image
        return image_url_or_urls

    def _prepare_images_structure(self, images: Any, expected_ndims: int = 3) -> list[Any]:
        """Flatten the input into a list of single images (PIL images or 2-D/3-D arrays)."""
        images = self.fetch_images(images)
        items = images if isinstance(images, (list, tuple)) else [images]
        flat: list[Any] = []
        for item in items:
            if isinstance(item, (list, tuple)):
                # One nested level, e.g. a list of videos given as lists of frames.
                flat.extend(self._prepare_images_structure(list(item), expected_ndims))
            elif isinstance(item, Image.Image):
                flat.append(item)
            elif hasattr(item, "ndim") and hasattr(item, "shape"):
                if item.ndim == 4:
                    flat.extend(list(item))
                elif item.ndim in (2, 3):
                    flat.append(item)
                else:
                    raise ValueError(
                        f"Array images must have 2 ([H, W]), 3 ([H, W, C] or [C, H, W]) or 4 ([N, ...]) dimensions, "
                        f"got shape {tuple(item.shape)}."
                    )
            else:
                raise ValueError(
                    f"Unsupported image type {type(item).__name__}; expected a PIL image, a local path, a NumPy "
                    "array or a torch tensor."
                )
        if not flat:
            raise ValueError("No images were given to the image processor.")
        return flat

    def process_image(  # type: ignore[override]  # a single image in, as the backend calls it
        self,
        image: Any,
        input_data_format: str | ChannelDimension | None = None,
        **kwargs: Any,
    ) -> np.ndarray:
        """Convert one input image to a `[3, h, w]` `uint8` RGB array the way the reference does.

        Arrays are turned into PIL images first, so that RGBA compositing and channel expansion are the exact PIL
        operations the reference applies to files.
        """
        if not isinstance(image, Image.Image):
            image = _array_to_pil(image, input_data_format)
        elif image.mode in _HIGH_DEPTH_MODES:
            # PIL's convert("RGB") clips 16-bit / 32-bit values at 255 (a 16-bit PNG would become almost white):
            # read the values at their real depth and scale them like arrays of that type instead.
            image = _array_to_pil(_high_depth_array(image), ChannelDimension.LAST)
        if image.mode == "RGBA":
            # Reference: only RGBA is composited onto white; LA/PA/P-with-transparency are converted directly.
            background = Image.new("RGBA", image.size, (_WHITE, _WHITE, _WHITE, 255))
            image = Image.alpha_composite(background, image)
        rgb = np.asarray(image.convert("RGB"), dtype=np.uint8)
        return np.ascontiguousarray(rgb.transpose(2, 0, 1))

    # ------------------------------------------------------------------ processing

    def _preprocess(  # type: ignore[override]  # this processor's own options (valid_kwargs), not the resize ones
        self,
        images: list[np.ndarray],
        mode: str,
        target_size: int,
        patch_size: int,
        resample: PILImageResampling | int | None,
        do_rescale: bool,
        rescale_factor: float,
        do_normalize: bool,
        image_mean: float | tuple[float, ...] | None,
        image_std: float | tuple[float, ...] | None,
        return_tensors: str | TensorType | None,
        **kwargs: Any,
    ) -> BatchFeature:
        """Resize, crop or pad each `[3, h, w]` `uint8` image, unify the sizes, then rescale.

        Returns
        -------
        BatchFeature
            `pixel_values` of shape `[N, 3, H, W]` (`float32` in `[0, 1]` with the default options).
        """
        self._check_geometry(mode, target_size, patch_size)
        resample = PILImageResampling.BICUBIC if resample is None else resample

        frames = [self._resize_crop_pad(image, mode, target_size, patch_size, resample) for image in images]

        shapes = {frame.shape[1:] for frame in frames}
        if len(shapes) > 1:
            max_height = max(height for height, _ in shapes)
            max_width = max(width for _, width in shapes)
            logger.warning(
                f"Images of one call were preprocessed to different sizes {sorted(shapes)}; centre-padding all of "
                f"them with white to {max_height}x{max_width} (HxW), as the official VGGT preprocessing does. "
                "Use mode='pad' or frames of one aspect ratio to avoid the padding."
            )
            frames = [_pad_centered(frame, max_height, max_width) for frame in frames]

        pixel_values = np.stack(frames).astype(np.float32)
        if do_rescale:
            # Divide by 1 / rescale_factor (255.0 in float32) rather than multiply by 1 / 255: this is what the
            # reference's ToTensor does, and it makes the output bit-identical to uint8 / 255.
            pixel_values = pixel_values / np.float32(1.0 / rescale_factor)
        if do_normalize:
            mean = np.asarray(image_mean, dtype=np.float32).reshape(-1, 1, 1)
            std = np.asarray(image_std, dtype=np.float32).reshape(-1, 1, 1)
            pixel_values = (pixel_values - mean) / std

        return BatchFeature(data={"pixel_values": pixel_values}, tensor_type=return_tensors)

    def _resize_crop_pad(
        self,
        image: np.ndarray,
        mode: str,
        target_size: int,
        patch_size: int,
        resample: PILImageResampling | int,
    ) -> np.ndarray:
        """One `[3, h, w]` `uint8` image -> `[3, H, W]` `uint8`, following the reference step by step."""
        _, height, width = image.shape
        new_height, new_width = self.get_resized_size(height, width, mode, target_size, patch_size)
        pil_image = Image.fromarray(np.ascontiguousarray(image.transpose(1, 2, 0)))  # uint8 [h, w, 3] -> RGB
        resized = np.asarray(pil_image.resize((new_width, new_height), resample), dtype=np.uint8).transpose(2, 0, 1)

        if mode == "crop" and new_height > target_size:
            start_y = (new_height - target_size) // 2
            resized = resized[:, start_y : start_y + target_size, :]
        elif mode == "pad":
            resized = _pad_centered(resized, target_size, target_size)
        return np.ascontiguousarray(resized)


def _pad_centered(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Pad a `[C, h, w]` image with white to `[C, height, width]`; top/left get `pad // 2`, as in the reference."""
    pad_height = height - image.shape[1]
    pad_width = width - image.shape[2]
    if pad_height == 0 and pad_width == 0:
        return image
    top, left = pad_height // 2, pad_width // 2
    return np.pad(
        image,
        ((0, 0), (top, pad_height - top), (left, pad_width - left)),
        mode="constant",
        constant_values=_WHITE,
    )


def _array_to_pil(image: Any, input_data_format: str | ChannelDimension | None) -> Image.Image:
    """Convert a `[H, W]`, `[H, W, C]` or `[C, H, W]` array or tensor (`C` in 1, 3, 4) to a PIL image."""
    if hasattr(image, "detach"):  # torch.Tensor, without importing torch here
        image = image.detach().cpu().numpy()
    array = np.asarray(image)
    if array.ndim == 3:
        if input_data_format is None:
            input_data_format = infer_channel_dimension_format(array, num_channels=(1, 3, 4))
        if ChannelDimension(input_data_format) == ChannelDimension.FIRST:
            array = array.transpose(1, 2, 0)
        if array.shape[-1] == 1:
            array = array[..., 0]
    if array.ndim == 3 and array.shape[-1] not in (3, 4):
        raise ValueError(f"Array images need 1, 3 or 4 channels, got shape {array.shape}.")

    array = _to_uint8(array)

    # uint8 [H, W] -> "L", [H, W, 3] -> "RGB", [H, W, 4] -> "RGBA"
    return Image.fromarray(np.ascontiguousarray(array))


# PIL modes holding more than 8 bits per value: 16-bit integers (PNG / TIFF), 32-bit integers and 32-bit floats.
_HIGH_DEPTH_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I", "F")


def _high_depth_array(image: Image.Image) -> np.ndarray:
    """The values of a high-depth grayscale PIL image as a `uint16` or float array ([H, W]).

    Mode ``I`` (32-bit integers, which older Pillows also use for 16-bit PNGs) is read as 16-bit data and must hold
    values in 0..65535; mode ``F`` holds floats, which must lie in [0, 1] like float arrays.
    """
    array = np.asarray(image)
    if image.mode == "F":
        return array.astype(np.float32)
    if image.mode == "I":
        low, high = int(array.min(initial=0)), int(array.max(initial=0))
        if low < 0 or high > 65535:
            raise ValueError(
                f"A 32-bit integer (PIL mode 'I') image is read as 16-bit data and must hold values in 0..65535, got "
                f"[{low}, {high}]; convert it to 8 or 16 bits per channel."
            )
    return array.astype(np.uint16)


def _to_uint8(array: np.ndarray) -> np.ndarray:
    """Scale an image array to `uint8` by the shared rule of `input_checks` (8-bit, 16-bit or [0, 1] floats)."""
    if np.issubdtype(array.dtype, np.floating):
        if array.size:
            with np.errstate(invalid="ignore"):
                low, high = float(np.min(array)), float(np.max(array))
            check_unit_range(low, high, "image")
        return np.round(np.clip(array, 0.0, 1.0) * 255.0).astype(np.uint8)
    if array.dtype == np.uint8:
        return array
    scale = integer_full_scale(array.dtype.name, "image")
    # Through floats in [0, 1], like float images: 65535 -> 255, 257 * k -> k.
    return np.round(array.astype(np.float32) / np.float32(scale) * 255.0).astype(np.uint8)


__all__ = ["StreamVGGTImageProcessor", "StreamVGGTImageProcessorKwargs"]
