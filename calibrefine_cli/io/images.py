"""Image messages -> BGR uint8 arrays (CompressedImage jpeg/png, Image rgb8/bgr8/mono8/bayer)."""

from __future__ import annotations

import numpy as np

from calibrefine_cli.errors import InputError

RAW_ENCODINGS = ("rgb8", "bgr8", "mono8", "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8")


def decode_image(payload: bytes | np.ndarray, encoding: str, width: int = 0, height: int = 0) -> np.ndarray:
    """Decode stored image bytes to an (H, W, 3) uint8 BGR array.

    Args:
        payload: the message's data bytes as stored by `calib extract`.
        encoding: 'jpeg', 'png' (compressed) or a raw encoding from RAW_ENCODINGS.
        width, height: pixels, for raw encodings.
    """
    import cv2

    buffer = np.frombuffer(payload, np.uint8) if isinstance(payload, bytes | bytearray) else payload
    if encoding in ("jpeg", "png"):
        image = cv2.imdecode(buffer, cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(
                f"cannot decode a {encoding} image ({buffer.size} bytes); the bag may be corrupt"
            )
        return image
    if encoding not in RAW_ENCODINGS:
        raise InputError(
            f"unsupported image encoding '{encoding}'; supported: jpeg, png, {', '.join(RAW_ENCODINGS)}"
        )
    channels = 3 if encoding in ("rgb8", "bgr8") else 1
    expected = width * height * channels
    if buffer.size < expected:
        raise InputError(
            f"{encoding} image holds {buffer.size} bytes, {expected} expected for {width}x{height}"
        )
    array = (
        buffer[:expected].reshape(height, width, channels)
        if channels == 3
        else buffer[:expected].reshape(height, width)
    )
    if encoding == "bgr8":
        return np.ascontiguousarray(array)
    if encoding == "rgb8":
        return cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    if encoding == "mono8":
        return cv2.cvtColor(array, cv2.COLOR_GRAY2BGR)
    bayer = {
        "bayer_rggb8": cv2.COLOR_BayerRG2BGR,
        "bayer_bggr8": cv2.COLOR_BayerBG2BGR,
        "bayer_gbrg8": cv2.COLOR_BayerGB2BGR,
        "bayer_grbg8": cv2.COLOR_BayerGR2BGR,
    }[encoding]
    return cv2.cvtColor(array, bayer)


def compressed_encoding(format_field: str) -> str:
    """Map a CompressedImage.format string ('jpeg', 'bgr8; jpeg compressed bgr8', 'png') to jpeg|png."""
    text = format_field.lower()
    if "png" in text:
        return "png"
    if "jpeg" in text or "jpg" in text or text.strip() == "":
        return "jpeg"
    raise InputError(f"unsupported CompressedImage format '{format_field}'; only jpeg and png are supported")
