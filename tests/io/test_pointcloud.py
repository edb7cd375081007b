from types import SimpleNamespace

import numpy as np
import pytest

from calibrefine_cli.errors import InputError
from calibrefine_cli.io.pointcloud import cloud_to_array


def field(name: str, offset: int, datatype: int) -> SimpleNamespace:
    return SimpleNamespace(name=name, offset=offset, datatype=datatype, count=1)


def message(
    dtype: np.dtype,
    points: np.ndarray,
    fields: list[SimpleNamespace],
    big: bool = False,
    height: int = 1,
    row_pad: int = 0,
) -> SimpleNamespace:
    width = len(points) // height
    data = points.tobytes()
    row_step = dtype.itemsize * width + row_pad
    if row_pad:
        rows = [
            data[r * dtype.itemsize * width : (r + 1) * dtype.itemsize * width] + b"\0" * row_pad
            for r in range(height)
        ]
        data = b"".join(rows)
    return SimpleNamespace(
        width=width,
        height=height,
        fields=fields,
        point_step=dtype.itemsize,
        row_step=row_step,
        is_bigendian=big,
        data=np.frombuffer(data, np.uint8),
    )


def reference(count: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.normal(0, 10, (count, 3))


def test_velodyne_style_padded_layout() -> None:
    dtype = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "ring"],
            "formats": ["<f4"] * 4 + ["<u2"],
            "offsets": [0, 4, 8, 16, 20],
            "itemsize": 22,
        }
    )
    xyz = reference(50)
    points = np.zeros(50, dtype)
    points["x"], points["y"], points["z"] = xyz.T
    points["intensity"] = 7.0
    points["ring"] = np.arange(50) % 16
    out, dropped = cloud_to_array(
        message(
            dtype,
            points,
            [
                field("x", 0, 7),
                field("y", 4, 7),
                field("z", 8, 7),
                field("intensity", 16, 7),
                field("ring", 20, 4),
            ],
        )
    )
    assert dropped == 0
    np.testing.assert_array_equal(out[:, :3], xyz.astype(np.float32))
    np.testing.assert_array_equal(out[:, 4], np.arange(50) % 16)


def test_big_endian_float64_organized_with_nans_and_row_padding() -> None:
    dtype = np.dtype(
        {
            "names": ["x", "y", "z", "extra"],
            "formats": [">f8", ">f8", ">f8", ">i4"],
            "offsets": [0, 8, 16, 24],
            "itemsize": 32,
        }
    )
    xyz = reference(40)
    xyz[[3, 17]] = np.nan
    points = np.zeros(40, dtype)
    points["x"], points["y"], points["z"] = xyz.T
    out, dropped = cloud_to_array(
        message(
            dtype,
            points,
            [field("x", 0, 8), field("y", 8, 8), field("z", 16, 8), field("extra", 24, 5)],
            big=True,
            height=4,
            row_pad=6,
        )
    )
    assert dropped == 2
    finite = np.isfinite(xyz).all(axis=1)
    np.testing.assert_allclose(out[:, :3], xyz[finite], rtol=1e-6)
    assert (out[:, 3] == 0).all() and (out[:, 4] == -1).all()


def test_missing_xyz_field_is_a_clear_error() -> None:
    dtype = np.dtype({"names": ["x", "y"], "formats": ["<f4", "<f4"], "offsets": [0, 4], "itemsize": 8})
    points = np.zeros(3, dtype)
    with pytest.raises(InputError, match="no 'z' field"):
        cloud_to_array(message(dtype, points, [field("x", 0, 7), field("y", 4, 7)]))
