"""Image messages -> BGR uint8 arrays (CompressedImage jpeg/png; Image in the encodings of RAW_ENCODINGS)."""

from __future__ import annotations

import numpy as np

from calibrefine_cli.errors import InputError

# Each raw sensor_msgs/Image encoding read, by its lower-case name (as `calib extract` stores it): bytes per pixel
# and the OpenCV conversion to BGR (None: already BGR). 8UC3 / 8UC4 are taken as BGR / BGRA (the cv_bridge
# convention); yuv422 is UYVY (ROS 1's name for it) and yuv422_yuy2 is YUYV. The 16-bit grey encodings
# (SIXTEEN_BIT: thermal and machine-vision cameras) are stored little-endian and mapped to 8 bits by one linear map
# for the whole bag (`sixteen_bit_range`), so that every frame is on the scale the camera detector compares.
RAW_ENCODINGS: dict[str, tuple[int, str | None]] = {
    "bgr8": (3, None),
    "8uc3": (3, None),
    "rgb8": (3, "COLOR_RGB2BGR"),
    "bgra8": (4, "COLOR_BGRA2BGR"),
    "8uc4": (4, "COLOR_BGRA2BGR"),
    "rgba8": (4, "COLOR_RGBA2BGR"),
    "mono8": (1, "COLOR_GRAY2BGR"),
    "8uc1": (1, "COLOR_GRAY2BGR"),
    "bayer_rggb8": (1, "COLOR_BayerRG2BGR"),
    "bayer_bggr8": (1, "COLOR_BayerBG2BGR"),
    "bayer_gbrg8": (1, "COLOR_BayerGB2BGR"),
    "bayer_grbg8": (1, "COLOR_BayerGR2BGR"),
    "yuv422": (2, "COLOR_YUV2BGR_UYVY"),
    "uyvy": (2, "COLOR_YUV2BGR_UYVY"),
    "yuv422_yuy2": (2, "COLOR_YUV2BGR_YUYV"),
    "yuyv": (2, "COLOR_YUV2BGR_YUYV"),
    "mono16": (2, "COLOR_GRAY2BGR"),
    "16uc1": (2, "COLOR_GRAY2BGR"),
}
SIXTEEN_BIT = ("mono16", "16uc1")
CHROMA_PAIRED = ("yuv422", "uyvy", "yuv422_yuy2", "yuyv")  # 4:2:2: two neighbouring pixels share one chroma

SUPPORTED_IMAGES = (
    f"supported: CompressedImage in jpeg or png, Image in {', '.join(RAW_ENCODINGS)}; "
    "republish the topic in one of them (e.g. compressed with image_transport) and record it again"
)

REDUCED_FLAGS = {
    1: "IMREAD_COLOR",
    2: "IMREAD_REDUCED_COLOR_2",
    4: "IMREAD_REDUCED_COLOR_4",
    8: "IMREAD_REDUCED_COLOR_8",
}


def decode_image(
    payload: bytes | np.ndarray,
    encoding: str,
    width: int = 0,
    height: int = 0,
    reduction: int = 1,
    grey_range: tuple[float, float] | None = None,
) -> np.ndarray:
    """Decode stored image bytes to an (H, W, 3) uint8 BGR array, optionally at reduced size.

    Args:
        payload: the message's data bytes as stored by `calib extract`.
        encoding: 'jpeg', 'png' (compressed) or a raw encoding from RAW_ENCODINGS.
        width, height: pixels, for raw encodings.
        reduction: 1, 2, 4 or 8: the image comes out about that many times smaller per side
            (ceil(W / reduction) x ceil(H / reduction)); a JPEG is then decoded at that size directly
            (DCT scaling), which is much cheaper than decoding it whole and resizing.
        grey_range: for a 16-bit encoding, the (low, high) counts that map to 0 and 255 (`sixteen_bit_range`).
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
        raise InputError(f"unsupported image encoding '{encoding}'; {SUPPORTED_IMAGES}")
    channels, conversion = RAW_ENCODINGS[encoding]
    if encoding in CHROMA_PAIRED and width % 2:
        raise InputError(f"a {encoding} image needs an even width (pixel pairs share chroma), not {width}")
    expected = width * height * channels
    if buffer.size < expected:
        raise InputError(
            f"{encoding} image holds {buffer.size} bytes, {expected} expected for {width}x{height}"
        )
    if encoding in SIXTEEN_BIT:
        if grey_range is None:
            raise ValueError(f"a {encoding} image needs grey_range, the counts that map to 0 and 255")
        array = to_eight_bits(buffer[:expected].view("<u2").reshape(height, width), grey_range)
    else:
        array = buffer[:expected].reshape((height, width, channels) if channels > 1 else (height, width))
    image = (
        np.ascontiguousarray(array) if conversion is None else cv2.cvtColor(array, getattr(cv2, conversion))
    )
    if reduction == 1:
        return image
    size = (-(-width // reduction), -(-height // reduction))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def to_eight_bits(counts: np.ndarray, grey_range: tuple[float, float]) -> np.ndarray:
    """(H, W) uint16 counts -> (H, W) uint8: low..high of grey_range mapped linearly onto 0..255, clipped."""
    low, high = grey_range
    scale = 255.0 / max(high - low, 1.0)
    return np.clip((counts.astype(np.float32) - low) * scale + 0.5, 0, 255).astype(np.uint8)


def sixteen_bit_range(samples: np.ndarray) -> tuple[float, float]:
    """(low, high) counts for a 16-bit camera from its pixels sampled over the bag: the 0.1st and 99.9th
    percentiles, widened by a tenth of their span on each side so that a hotter or brighter object is not cut."""
    low, high = (float(value) for value in np.percentile(samples, [0.1, 99.9]))
    margin = 0.1 * max(high - low, 1.0)
    return max(low - margin, 0.0), min(high + margin, 65535.0)


def compressed_encoding(format_field: str) -> str:
    """Map a CompressedImage.format string ('jpeg', 'bgr8; jpeg compressed bgr8', 'png') to jpeg|png."""
    text = format_field.lower()
    if "png" in text:
        return "png"
    if "jpeg" in text or "jpg" in text or text.strip() == "":
        return "jpeg"
    raise InputError(f"unsupported CompressedImage format '{format_field}'; only jpeg and png are supported")
