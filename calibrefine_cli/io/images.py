"""Image messages -> BGR uint8 arrays (CompressedImage jpeg/png, Image rgb8/bgr8/mono8/bayer)."""

from __future__ import annotations

import numpy as np

from calibrefine_cli.errors import InputError

RAW_ENCODINGS = ("rgb8", "bgr8", "mono8", "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8")


REDUCED_FLAGS = {
    1: "IMREAD_COLOR",
    2: "IMREAD_REDUCED_COLOR_2",
    4: "IMREAD_REDUCED_COLOR_4",
    8: "IMREAD_REDUCED_COLOR_8",
}


def decode_image(
    payload: bytes | np.ndarray, encoding: str, width: int = 0, height: int = 0, reduction: int = 1
) -> np.ndarray:
    """Decode stored image bytes to an (H, W, 3) uint8 BGR array, optionally at reduced size.

    Args:
        payload: the message's data bytes as stored by `calib extract`.
        encoding: 'jpeg', 'png' (compressed) or a raw encoding from RAW_ENCODINGS.
        width, height: pixels, for raw encodings.
        reduction: 1, 2, 4 or 8: the image comes out about that many times smaller per side
            (ceil(W / reduction) x ceil(H / reduction)); a JPEG is then decoded at that size directly
            (DCT scaling), which is much cheaper than decoding it whole and resizing.
    """
    import cv2

    if reduction not in REDUCED_FLAGS:
        raise ValueError(f"reduction must be one of {sorted(REDUCED_FLAGS)}")
    buffer = np.frombuffer(payload, np.uint8) if isinstance(payload, bytes | bytearray) else payload
    if encoding in ("jpeg", "png"):
        image = cv2.imdecode(buffer, getattr(cv2, REDUCED_FLAGS[reduction]))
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
        image = np.ascontiguousarray(array)
    elif encoding == "rgb8":
        image = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    elif encoding == "mono8":
        image = cv2.cvtColor(array, cv2.COLOR_GRAY2BGR)
    else:
        bayer = {
            "bayer_rggb8": cv2.COLOR_BayerRG2BGR,
            "bayer_bggr8": cv2.COLOR_BayerBG2BGR,
            "bayer_gbrg8": cv2.COLOR_BayerGB2BGR,
            "bayer_grbg8": cv2.COLOR_BayerGR2BGR,
        }[encoding]
        image = cv2.cvtColor(array, bayer)
    if reduction == 1:
        return image
    size = (-(-width // reduction), -(-height // reduction))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def compressed_encoding(format_field: str) -> str:
    """Map a CompressedImage.format string ('jpeg', 'bgr8; jpeg compressed bgr8', 'png') to jpeg|png."""
    text = format_field.lower()
    if "png" in text:
        return "png"
    if "jpeg" in text or "jpg" in text or text.strip() == "":
        return "jpeg"
    raise InputError(f"unsupported CompressedImage format '{format_field}'; only jpeg and png are supported")
